"""``mardpg bench policy``: one UAV decision in onnxruntime (1 thread) beside torch eager, µs."""

from __future__ import annotations

import argparse


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        default=None,
        help="exported actor (.onnx); default: export a freshly initialised MARDPG actor",
    )
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--n", type=int, default=5000, help="timed decisions per backend")
    p.add_argument("--warmup", type=int, default=200, help="untimed decisions first")


def _stats(ts_s: list[float]) -> dict:
    import numpy as np

    a = np.asarray(ts_s) * 1e6
    return {"median": round(float(np.median(a)), 2), "p99": round(float(np.percentile(a, 99)), 2)}


def run(args: argparse.Namespace) -> int:
    import json
    import tempfile
    import time
    from pathlib import Path

    import numpy as np
    import torch

    from deploy.policy import OnnxPolicy
    from mardpg_train.export import export_actor
    from mardpg_train.networks import Actor

    if args.n < 10:
        raise ValueError(f"--n must be at least 10, got {args.n}")
    torch.set_num_threads(1)
    tmp = None
    if args.model is None:
        tmp = tempfile.TemporaryDirectory()
        actor = Actor()
        model = export_actor(
            actor,
            Path(tmp.name) / "actor.onnx",
            algo="mardpg",
            agent_index=0,
            sharing="all",
            train_config={"untrained": True},
            metrics=None,
            spec=actor.spec,
        )
    else:
        model = Path(args.model)
    pol = OnnxPolicy(model)
    # torch eager on the same architecture (timing does not depend on the weights)
    actor = Actor(pol.spec, hidden_size=pol.hidden_size or 64, recurrent=pol.recurrent).eval()
    rng = np.random.default_rng(0)
    obs = rng.uniform(0, 1, size=(args.n + args.warmup, 1, pol.spec.obs_dim)).astype(np.float32)

    sess = pol.sessions[0]
    h = np.zeros((1, pol.hidden_size), np.float32)
    c = np.zeros((1, pol.hidden_size), np.float32)
    ort_t = []
    for i in range(len(obs)):
        t = time.perf_counter()
        if pol.recurrent:
            _, h, c = sess.run(None, {"obs": obs[i], "h": h, "c": c})
        else:
            sess.run(None, {"obs": obs[i]})
        ort_t.append(time.perf_counter() - t)
    pol.reset_n(1)
    step_t = []
    for i in range(len(obs)):
        t = time.perf_counter()
        pol.step(obs[i])
        step_t.append(time.perf_counter() - t)
    th, tc = actor.initial_state(1) if pol.recurrent else (None, None)
    torch_t = []
    with torch.inference_mode():
        tobs = torch.from_numpy(obs)
        for i in range(len(obs)):
            t = time.perf_counter()
            _, th, tc = actor.step(tobs[i], th, tc)
            torch_t.append(time.perf_counter() - t)
    w = args.warmup
    res = {
        "model": str(args.model or "untrained MARDPG actor (exported on the fly)"),
        "recurrent": pol.recurrent,
        "hidden_size": pol.hidden_size,
        "n": args.n,
        "onnxruntime_us": _stats(ort_t[w:]),
        "onnx_policy_step_us": _stats(step_t[w:]),
        "torch_us": _stats(torch_t[w:]),
        "threads": 1,
    }
    print(
        f"one UAV decision, {args.n} runs, 1 thread ({'LSTM' if pol.recurrent else 'MLP'} "
        f"hidden {pol.hidden_size})"
    )
    for k, lab in (
        ("onnxruntime_us", "onnxruntime session.run"),
        ("onnx_policy_step_us", "OnnxPolicy.step"),
        ("torch_us", "torch eager"),
    ):
        print(f"  {lab:<24} median {res[k]['median']:8.1f} us   p99 {res[k]['p99']:8.1f} us")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
        print(f"wrote {args.json}")
    if tmp is not None:
        tmp.cleanup()
    return 0
