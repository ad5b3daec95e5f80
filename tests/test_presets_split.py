"""The presets' split by trajectory seed: ``held_out_after`` grows the training split without
moving the validation and test trajectories."""

import pytest

from deformjax.pipeline.presets import PRESETS, get_preset


def test_default_order_is_train_then_validation_then_test():
    p = get_preset("tiny", trajectories=6, split=(3, 2, 1), seed=10)
    assert p.held_out_after is None
    assert p.split_seeds() == {"train": (10, 11, 12), "val": (13, 14), "test": (15,)}
    assert p.split_indices() == {"train": [0, 1, 2], "val": [3, 4], "test": [5]}


@pytest.mark.parametrize("extra", [0, 1, 3, 7])
def test_added_training_trajectories_keep_validation_and_test_seeds(extra):
    base = get_preset("quick", trajectories=5, split=(3, 1, 1), held_out_after=3)
    grown = get_preset("quick", trajectories=5 + extra, split=(3 + extra, 1, 1), held_out_after=3)
    a, b = base.split_seeds(), grown.split_seeds()
    assert (b["val"], b["test"]) == (a["val"], a["test"])
    assert b["train"][:3] == a["train"]
    assert b["train"][3:] == tuple(range(5, 5 + extra))  # the new seeds follow the test one
    # every seed in exactly one split, and the indices name the same seeds
    assert sorted(sum(b.values(), ())) == list(grown.seeds)
    idx = grown.split_indices()
    assert {k: tuple(grown.seeds[i] for i in v) for k, v in idx.items()} == b


def test_held_out_after_is_capped_at_the_training_split():
    p = get_preset("quick", trajectories=3, split=(1, 1, 1), held_out_after=3)
    assert p.split_seeds() == {"train": (0,), "val": (1,), "test": (2,)}
    q = get_preset("quick", trajectories=6, split=(4, 1, 1), held_out_after=0)
    assert q.split_seeds() == {"train": (2, 3, 4, 5), "val": (0,), "test": (1,)}


def test_negative_held_out_after_is_refused():
    with pytest.raises(ValueError, match="held_out_after=-1 must be >= 0"):
        get_preset("quick", held_out_after=-1)


def test_every_preset_splits_its_seeds_disjointly():
    for p in PRESETS.values():
        seeds = p.split_seeds()
        assert tuple(len(seeds[k]) for k in ("train", "val", "test")) == p.split
        assert sorted(sum(seeds.values(), ())) == list(p.seeds)


def test_model_by_model_reaches_only_its_model():
    """The quick preset's rest-shape inputs and rest calibration go to the relational model; IN
    and PropNet, which refuse them, keep the thesis' inputs and rollouts
    (``pipeline.train.model_config`` builds all three)."""
    from types import SimpleNamespace

    from deformjax.pipeline.train import model_config

    p = PRESETS["quick"]
    rest = {"rest_displacement": True, "rest_strain": True, "rest_calibration": True}
    assert p.model_fields("relational") == rest
    assert p.model_fields("in") == p.model_fields("propnet") == {}
    ctx = SimpleNamespace(preset=p)
    cfgs = {m: model_config(ctx, m) for m in p.models}
    assert cfgs["relational"].rest_strain and cfgs["relational"].rest_displacement
    assert cfgs["relational"].rest_calibration
    thesis_models = ("in", "propnet")
    assert not any(cfgs[m].rest_strain or cfgs[m].rest_displacement for m in thesis_models)
    assert not any(cfgs[m].rest_calibration for m in thesis_models)
    assert p.to_dict()["model_by_model"] == {"relational": p.model_fields("relational")}


def test_model_by_model_refuses_unknown_models():
    with pytest.raises(ValueError, match="model_by_model names unknown model"):
        get_preset("quick", model_by_model=(("gns", (("effect", 8),)),))
