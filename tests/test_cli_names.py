"""One flag name per concept across the commands (the older spellings still parse)."""

from __future__ import annotations

import argparse

import pytest

from mardpg_nav.commands import eval as eval_cmd
from mardpg_nav.commands import fly, hil, train


def _parse(configure, argv):
    p = argparse.ArgumentParser()
    configure(p)
    return p.parse_args(argv)


@pytest.mark.parametrize("old", ["--noise", "--range-sigma"])
def test_rangefinder_noise_is_range_sigma_everywhere(old):
    assert _parse(eval_cmd.configure, [old, "0.5"]).noise == 0.5
    assert _parse(hil.configure, ["--model", "m.onnx", old, "0.5"]).noise == 0.5
    assert (
        _parse(
            fly.configure, ["--model", "m", "--goal", "1,2,-3", "--range-sigma", "0.5"]
        ).range_sigma
        == 0.5
    )
    flag = "--noise-sigma" if old == "--noise" else old
    assert train.given(_parse(train.configure, [flag, "0.5"])) == {"noise_sigma": 0.5}
    for configure in (eval_cmd.configure, hil.configure, train.configure):
        p = argparse.ArgumentParser()
        configure(p)
        assert "--range-sigma" in p.format_help()
