"""Options of comma-separated numbers (``--roi X,Y,W,H``, ``--color R,G,B``, ...) given a
negative number: the option's own check says what is wrong, whether the value follows the flag
(``--roi -10,20,300,400``, which argparse alone reads as an option and answers "expected one
argument") or is joined to it (``--roi=-10,...``). Parsing only: nothing is read or written.
"""

import pytest

from deformjax import cli

# command, the arguments it needs, the option, a value with a negative number, what is said
CASES = [
    ("track-video", ["frames"], "--roi", "-10,20,300,400", "W, H > 0, got '-10,20,300,400'"),
    ("track", ["--demo"], "--roi", "-10,20,300,400", "W, H > 0, got '-10,20,300,400'"),
    ("track", ["--demo"], "--color", "-1,128,128", "in 0..255, got '-1,128,128'"),
    ("track", ["--demo"], "--depth-range", "-0.1,0.5", "0 <= NEAR < FAR, got '-0.1,0.5'"),
    ("track", ["--demo"], "--finger-ids", "-1,1,2", "integers >= 0 (ArUco's), got '-1,1,2'"),
    ("track-video", ["frames"], "--pusher-color", "-1,0,0", "in 0..255, got (-1, 0, 0)"),
    ("train", ["ds.npz", "-o", "run"], "--node-encoder", "-64,64", ">= 1, got '-64,64'"),
]


@pytest.mark.parametrize("joined", [False, True], ids=["spaced", "joined"])
@pytest.mark.parametrize("command, needed, option, value, said", CASES)
def test_a_negative_number_reaches_the_options_check(
    command, needed, option, value, said, joined, capsys, tmp_path
):
    given = [f"{option}={value}"] if joined else [option, value]
    argv = [command, *needed, *given, "--out", str(tmp_path / "t.npz")]
    if command == "train":
        argv = argv[:-2]
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}: " in err and said in err
    assert "expected one argument" not in err
    assert not (tmp_path / "t.npz").exists()


def test_a_good_rectangle_and_a_word_that_is_no_number_parse_as_before(capsys):
    args = cli.build_parser("track-video").parse_args(
        ["track-video", "frames", "--roi", "10,20,30,40", "--out", "t.npz"]
    )
    assert args.roi == (10, 20, 30, 40)
    with pytest.raises(SystemExit):  # an option's name where a value belongs stays an error
        cli.main(["track-video", "frames", "--roi", "--out", "t.npz"])
    assert "argument --roi: expected one argument" in capsys.readouterr().err
