"""A preset's graph dataset can be built from the flow-guided BC-GNG's tracks
(``dynamics_method="bcgng_flow"``): the ``track`` stage makes them for every trajectory, the
dataset's key changes with them, and the observations are reused. The keys come from
:func:`deformjax.pipeline.run.plan` (the real stage functions over a planning runner, which
builds nothing)."""

from __future__ import annotations

import dataclasses

import pytest

from deformjax.pipeline import run as pipeline_run
from deformjax.pipeline.presets import DYNAMICS_METHODS, get_preset

BASE = get_preset("tiny", trajectories=4, split=(2, 1, 1))


def test_flow_guided_tracks_feed_the_dataset_and_change_its_key():
    base = pipeline_run.plan(BASE)
    flow = pipeline_run.plan(dataclasses.replace(BASE, dynamics_method="bcgng_flow"))
    obj = BASE.figure_object
    want = {f"track/{obj}/{s:03d}/bcgng_flow-qe{BASE.qe_max:g}" for s in BASE.seeds}
    assert want <= flow.keys()  # every trajectory tracked with the flow, not only the evaluated
    # the thesis' BC-GNG tracks of the trajectories not evaluated are no longer needed
    thesis_only = {f"track/{obj}/{s:03d}/bcgng-qe{BASE.qe_max:g}" for s in BASE.seeds[1:]}
    assert thesis_only <= base.keys() and not thesis_only & flow.keys()
    assert flow[f"dataset/{obj}"] != base[f"dataset/{obj}"]
    observed = [n for n in base if n.startswith("observe/")]
    assert observed and all(flow[n] == base[n] for n in observed)  # the same trajectories


@pytest.mark.parametrize("method", ["gng_flow", "bcgng_flows", "propnet"])
def test_an_unknown_dynamics_method_is_refused_by_name(method):
    with pytest.raises(ValueError, match=f"dynamics_method '{method}'.*choose from"):
        dataclasses.replace(BASE, dynamics_method=method)
    assert method not in DYNAMICS_METHODS


def test_reproduce_flag_sets_the_dynamics_tracks_and_the_real_preset_refuses_it(capsys):
    import argparse

    from deformjax import cli
    from deformjax.commands import reproduce

    parser = argparse.ArgumentParser()
    reproduce.add_arguments(parser)
    plain = reproduce.preset_from_args(parser.parse_args(["--preset", "thesis"]))
    assert plain.dynamics_method == "bcgng"  # Chapter 4's tracks unless asked
    flow = parser.parse_args(["--preset", "thesis", "--dynamics-method", "bcgng_flow"])
    assert reproduce.preset_from_args(flow).dynamics_method == "bcgng_flow"
    assert cli.main(["reproduce", "--preset", "real", "--dynamics-method", "bcgng_flow"]) == 2
    assert "--dynamics-method: options of the synthetic presets" in capsys.readouterr().err
