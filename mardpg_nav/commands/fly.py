"""``mardpg fly``: the onboard runtime for one UAV (numpy + onnxruntime + pymavlink only)."""

from __future__ import annotations

import argparse

from deploy.flyargs import configure, parse_goal, setup_from_args

__all__ = ["configure", "parse_goal", "run", "setup_from_args"]


def run(args: argparse.Namespace) -> int:
    import sys

    from deploy.runtime import Runtime, run_realtime
    from deploy.states import State

    cfg = setup_from_args(args)
    rt = Runtime(cfg)
    code = run_realtime(rt)
    if rt.state is State.FAILED:
        print(f"mardpg fly: error: {rt.reason}", file=sys.stderr)
    return code
