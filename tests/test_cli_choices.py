"""The choices of `deformjax reproduce` and `deformjax train` are the library's: read from the
built parser, each flag's choices equal the constant that validates the same setting (the
presets' MODELS, METHODS, MOTIONS, PRESETS; TrainConfig's and ModelConfig's), so the command line
can neither offer a value the library refuses nor hide one it takes."""

import argparse

import pytest

from deformjax import cli


def command_choices(command: str) -> dict[str, tuple]:
    """{option string: its choices} of ``command``, from the parser `cli.main` builds."""
    parser = cli.build_parser(command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {
        option: tuple(action.choices)
        for action in sub.choices[command]._actions
        if action.choices is not None
        for option in action.option_strings
    }


@pytest.fixture(scope="module")
def choices() -> dict[str, tuple]:
    return command_choices("reproduce")


def test_reproduce_choices_are_the_presets_constants(choices):
    from deformjax.pipeline import presets

    assert choices["--model"] == presets.MODELS
    assert choices["--models"] == presets.MODELS
    assert choices["--methods"] == presets.METHODS
    assert choices["--motion"] == presets.MOTIONS
    assert set(choices["--preset"]) == {*presets.PRESETS, "real"}


def test_reproduce_dynamics_methods_are_bcgngs_of_the_presets(choices):
    """`--dynamics-method` offers BC-GNG's tracks, the thesis' and the flow-guided ones: both
    are methods a preset takes (a subset of DYNAMICS_METHODS, which also holds GNG's and
    C-GNG's)."""
    from deformjax.pipeline import presets

    assert choices["--dynamics-method"] == ("bcgng", "bcgng" + presets.FLOW_SUFFIX)
    assert set(choices["--dynamics-method"]) <= set(presets.DYNAMICS_METHODS)


def test_reproduce_training_choices_are_train_configs(choices):
    """The two choices written out (TrainConfig's module imports JAX, `--help` must not)."""
    from deformjax.dynamics.normalisation import NORMALISATIONS
    from deformjax.dynamics.train_config import SELECT_BY

    assert choices["--normalisation"] == NORMALISATIONS
    assert choices["--select-by"] == SELECT_BY


def test_every_choice_reaches_a_valid_preset(choices):
    """Each value offered builds a preset the library accepts (`preset_from_args`)."""
    from deformjax.commands import reproduce

    parser = cli.build_parser("reproduce")
    for option in ("--models", "--methods", "--dynamics-method", "--motion"):
        for value in choices[option]:
            args = parser.parse_args(["reproduce", "--preset", "tiny", option, value])
            reproduce.preset_from_args(args)


def test_train_choices_are_the_configs_constants():
    """`deformjax train` writes its choices out (`--help` imports no JAX); each equals the
    constant its TrainConfig or ModelConfig field is validated against."""
    from deformjax.dynamics import models
    from deformjax.dynamics import train_config as TC
    from deformjax.dynamics.normalisation import NORMALISATIONS

    choices = command_choices("train")
    assert choices["--normalisation"] == NORMALISATIONS
    assert choices["--select-by"] == TC.SELECT_BY
    assert choices["--lr-schedule"] == TC.LR_SCHEDULES
    assert choices["--contact-rule"] == TC.CONTACT_RULES
    assert choices["--rotation-scale"] == TC.ROTATION_SCALES
    assert choices["--model"] == models.KINDS
    assert choices["--target"] == models.TARGETS
    assert choices["--contact-motion"] == models.CONTACT_MOTIONS
