"""The real preset's prediction study (``experiments/real_prediction_study.py``) with
:class:`~deformjax.dynamics.ModelConfig` fields added to every variant (JSON on stdout, as the
study prints it).

The study's ``--variant`` takes these fields itself now (``RealPreset.model_options``:
``--variant strain:rest_strain=true``); this script only appends the fields given before ``--``
to every variant after it (a run without ``--variant`` gets ``preset:`` with the fields), so the
commands written with it keep working:

    nice -n 10 python experiments/real_model_fields.py rest_geometry=True -- \\
        --tracks runs/rest_real_tracks --seeds 0 1 --folds lopo --variant preset:
    # the same as
    nice -n 10 python experiments/real_prediction_study.py --tracks runs/rest_real_tracks \\
        --seeds 0 1 --folds lopo --variant preset:rest_geometry=True
"""

from __future__ import annotations

import sys
from pathlib import Path


def with_fields(study_argv: list[str], fields: list[str]) -> list[str]:
    """``study_argv`` with ``fields`` (``FIELD=VALUE``) appended to the body of every
    ``--variant NAME:BODY`` (one ``--variant preset:FIELDS`` where there is none)."""
    out, found = [], False
    args = iter(study_argv)
    for arg in args:
        if arg == "--variant" or arg.startswith("--variant="):
            value = arg.partition("=")[2] if "=" in arg else next(args, "")
            name, _, body = value.partition(":")
            out += ["--variant", f"{name}:{','.join(filter(None, [body, *fields]))}"]
            found = True
        else:
            out.append(arg)
    if not found:
        out += ["--variant", f"preset:{','.join(fields)}"]
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    if "--" not in argv:
        raise SystemExit("usage: real_model_fields.py FIELD=VALUE ... -- STUDY_ARGUMENTS")
    cut = argv.index("--")
    fields = argv[:cut]
    for item in fields:
        if "=" not in item:
            raise SystemExit(f"{item!r}: give FIELD=VALUE with a ModelConfig field")
    sys.path.insert(0, str(Path(__file__).parent))
    import real_prediction_study as study

    return study.main(with_fields(argv[cut + 1 :], fields))


if __name__ == "__main__":
    raise SystemExit(main())
