"""One flag name per concept across the commands: --range-sigma and --uavs."""

from __future__ import annotations

import argparse

import pytest

from mardpg_nav.commands import eval as eval_cmd
from mardpg_nav.commands import fly, hil, train


def _parse(configure, argv):
    p = argparse.ArgumentParser()
    configure(p)
    return p.parse_args(argv)


def test_rangefinder_noise_is_range_sigma_everywhere():
    assert _parse(eval_cmd.configure, ["--range-sigma", "0.5"]).range_sigma == 0.5
    assert _parse(hil.configure, ["--model", "m.onnx", "--range-sigma", "0.5"]).range_sigma == 0.5
    fly_args = _parse(fly.configure, ["--model", "m", "--goal", "1,2,-3", "--range-sigma", "0.5"])
    assert fly_args.range_sigma == 0.5
    assert train.given(_parse(train.configure, ["--range-sigma", "0.5"])) == {"range_sigma": 0.5}
    for configure in (eval_cmd.configure, hil.configure, train.configure):
        p = argparse.ArgumentParser()
        configure(p)
        assert "--range-sigma" in p.format_help() and "--noise-sigma" not in p.format_help()


@pytest.mark.parametrize("old", ["--noise", "--noise-sigma"])
def test_the_old_noise_spellings_are_gone(old, capsys):
    for configure, argv in (
        (eval_cmd.configure, []),
        (hil.configure, ["--model", "m.onnx"]),
        (train.configure, []),
    ):
        with pytest.raises(SystemExit) as e:
            _parse(configure, argv + [old, "0.5"])
        assert e.value.code == 2 and old in capsys.readouterr().err


def test_team_size_is_uavs_everywhere():
    assert _parse(eval_cmd.configure, ["--uavs", "3"]).uavs == 3
    assert _parse(hil.configure, ["--model", "m.onnx", "--uavs", "3"]).uavs == 3
    assert train.given(_parse(train.configure, ["--uavs", "3"])) == {"uavs": 3}
