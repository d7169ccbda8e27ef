"""Flight log: one CSV row per control period plus a JSON summary (state changes, statistics)."""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np

CSV_COLUMNS = (
    "t_s",
    "state",
    "reason",
    "pos_n_m",
    "pos_e_m",
    "pos_d_m",
    "yaw_rad",
    "range_min_m",
    "range_mean_m",
    "goal_dist_m",
    "heading_rad",
    "climb_rad",
    "yaw_error_rad",
    "action_steer",
    "action_climb",
    "sp_vn_m_s",
    "sp_ve_m_s",
    "sp_vd_m_s",
    "sp_yaw_rad",
    "latency_us",
    "late_us",
)


class FlightLog:
    """``<dir>/<stem>.csv`` (rows as :data:`CSV_COLUMNS`) and ``<dir>/<stem>.json`` (summary)."""

    def __init__(self, log_dir: str | os.PathLike | None, stem: str | None = None):
        self.enabled = log_dir is not None
        self.transitions: list[dict] = []
        self.latency_us: list[float] = []
        self.late_us: list[float] = []
        self.summary: dict = {}
        if not self.enabled:
            return
        d = Path(log_dir)
        d.mkdir(parents=True, exist_ok=True)
        stem = stem or time.strftime("flight_%Y%m%d_%H%M%S") + f"_{os.getpid()}"
        self.csv_path = d / f"{stem}.csv"
        self.json_path = d / f"{stem}.json"
        self._f = open(self.csv_path, "w", newline="")  # noqa: SIM115 - closed in close()
        self._w = csv.writer(self._f)
        self._w.writerow(CSV_COLUMNS)
        self._last_flush = time.monotonic()

    def row(self, values: dict) -> None:
        lat = values.get("latency_us")
        if lat is not None and np.isfinite(lat):
            self.latency_us.append(float(lat))
            self.late_us.append(float(values.get("late_us", 0.0)))
        if not self.enabled:
            return
        out = []
        for c in CSV_COLUMNS:
            v = values.get(c, "")
            out.append(f"{v:.6g}" if isinstance(v, float) else v)
        self._w.writerow(out)
        now = time.monotonic()
        if now - self._last_flush > 1.0:
            self._f.flush()
            self._last_flush = now

    def transition(self, t_s: float, old: str, new: str, reason: str) -> None:
        self.transitions.append({"t_s": round(t_s, 4), "from": old, "to": new, "reason": reason})

    def stats(self) -> dict:
        def pct(a: list[float]) -> dict:
            if not a:
                return {"p50": None, "p99": None, "max": None, "n": 0}
            x = np.asarray(a)
            return {
                "p50": float(np.percentile(x, 50)),
                "p99": float(np.percentile(x, 99)),
                "max": float(x.max()),
                "n": int(x.size),
            }

        return {"latency_us": pct(self.latency_us), "late_us": pct(self.late_us)}

    def close(self, summary: dict) -> None:
        self.summary = {**summary, "transitions": self.transitions, **self.stats()}
        if not self.enabled:
            return
        self._f.close()
        tmp = self.json_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.summary, indent=2, default=str))
        os.replace(tmp, self.json_path)
