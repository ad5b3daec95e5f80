"""The real preset's prediction study (``experiments/real_prediction_study.py``) with
:class:`~deformjax.dynamics.ModelConfig` fields that the preset (``RealPreset``) does not set,
e.g. the relational model's rest geometry (JSON on stdout, as the study prints it).

Every model the study trains is the preset's (``pipeline.real.model_config``) with these fields
replaced; everything else (folds, seeds, variants of ``RealPreset`` fields, scores) is the
study's. Fields before ``--``, the study's arguments after it:

    nice -n 10 python experiments/real_model_fields.py rest_geometry=True -- \\
        --tracks runs/rest_real_tracks --seeds 0 1 --folds lopo --variant preset:
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path


def parse_fields(items: list[str]) -> dict:
    """``["rest_geometry=True", "propagation_steps=4"]`` -> ``{"rest_geometry": True, ...}``;
    unknown ``ModelConfig`` fields are refused by name."""
    from deformjax.dynamics import ModelConfig

    known = {f.name for f in dataclasses.fields(ModelConfig)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in known:
            raise SystemExit(f"{item!r}: give FIELD=VALUE with a ModelConfig field {sorted(known)}")
        if value in ("True", "False"):
            out[key] = value == "True"
        else:
            try:
                out[key] = int(value) if value.isdigit() else float(value)
            except ValueError:
                out[key] = value
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        raise SystemExit("usage: real_model_fields.py FIELD=VALUE ... -- STUDY_ARGUMENTS")
    cut = argv.index("--")
    fields = parse_fields(argv[:cut])
    sys.path.insert(0, str(Path(__file__).parent))
    import real_prediction_study as study

    from deformjax.pipeline import real as P

    preset_config = P.model_config
    P.model_config = lambda preset, layout: dataclasses.replace(
        preset_config(preset, layout), **fields
    )
    return study.main(argv[cut + 1 :])


if __name__ == "__main__":
    raise SystemExit(main())
