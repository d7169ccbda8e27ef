"""Named sweeps: the paper's table shapes (Section VI.D–E), one command each.

Scene-I of the paper is ``pillars``. Where the paper does not state a value (Table I's
density, Table II's scene) the choice is written here and in docs/EVALUATION.md.
"""

from __future__ import annotations

from .evaluation import Condition

SCENE_FAMILIES = ("pillars", "cylinders", "forest", "rings")
FIG9_DENSITIES = (0.1, 0.2, 0.3, 0.4, 0.5)


def _table1(scale: str) -> list[Condition]:
    # Table I: four scenes, 5 UAVs; density not given in the paper -> on the paper's axis 0.3,
    # the density of its Fig. 11 (Table I's trajectories); on the volume scale 0.2 (as Table V)
    d = 0.3 if scale == "paper" else 0.2
    return [Condition(scene=s, density=d, uavs=5, density_scale=scale) for s in SCENE_FAMILIES]


def _table2(scale: str) -> list[Condition]:
    # Table II: density 10 % / 50 % x 5 / 10 UAVs; scene not given -> Scene-I (pillars)
    return [
        Condition(scene="pillars", density=d, uavs=n, density_scale=scale)
        for d in (0.1, 0.5)
        for n in (5, 10)
    ]


def _table4(scale: str) -> list[Condition]:
    # Table IV: Scene-I, sigma = 0.1, 6 UAVs, density 10 % / 50 %
    return [
        Condition(scene="pillars", density=d, uavs=6, range_sigma=0.1, density_scale=scale)
        for d in (0.1, 0.5)
    ]


def _table5(scale: str) -> list[Condition]:
    # Table V: Scene-I, density 20 %, 6 UAVs, sigma = 0.1 / 0.5
    return [
        Condition(scene="pillars", density=0.2, uavs=6, range_sigma=s, density_scale=scale)
        for s in (0.1, 0.5)
    ]


def _fig9(scale: str) -> list[Condition]:
    # Fig. 9: success / trapped / collision / path efficiency vs density, each scene, 5 UAVs
    return [
        Condition(scene=s, density=d, uavs=5, density_scale=scale)
        for s in SCENE_FAMILIES
        for d in FIG9_DENSITIES
    ]


SWEEPS = {
    "table1": (_table1, "4 scenes, density 0.3 (volume scale: 0.2), 5 UAVs (paper Table I)"),
    "table2": (_table2, "pillars, density 0.1/0.5 x 5/10 UAVs (Table II)"),
    "table4": (_table4, "pillars, sigma 0.1, 6 UAVs, density 0.1/0.5 (Table IV)"),
    "table5": (_table5, "pillars, density 0.2, 6 UAVs, sigma 0.1/0.5 (Table V)"),
    "fig9": (_fig9, "4 scenes x density 0.1..0.5, 5 UAVs (Fig. 9)"),
}

# the metrics each sweep's Markdown table shows (the paper's columns), in order
SWEEP_COLUMNS = {
    "table1": (
        "success_rate",
        "success_ci95",
        "collision_rate",
        "collision_ci95",
        "uav_collision_rate",
        "trapped_rate",
    ),
    "table2": (
        "success_rate",
        "success_ci95",
        "collision_rate",
        "trapped_rate",
        "path_efficiency",
        "calc_time_ms",
    ),
    "table4": (
        "flight_distance_m",
        "flight_time_s",
        "collision_rate",
        "collision_ci95",
        "calc_time_ms",
    ),
    "table5": (
        "success_rate",
        "success_ci95",
        "collision_rate",
        "collision_ci95",
        "trapped_rate",
        "path_efficiency",
    ),
    "fig9": ("success_rate", "success_ci95", "trapped_rate", "collision_rate", "path_efficiency"),
}
ALL_COLUMNS = (
    "success_rate",
    "success_ci95",
    "collision_rate",
    "collision_ci95",
    "uav_collision_rate",
    "trapped_rate",
    "path_efficiency",
    "mean_reward",
    "flight_distance_m",
    "flight_time_s",
    "calc_time_ms",
)


def sweep_conditions(name: str, density_scale: str = "paper") -> list[Condition]:
    """The conditions of sweep ``name`` with densities on ``density_scale`` (paper | volume)."""
    if name not in SWEEPS:
        raise ValueError(f"unknown --sweep {name!r} (expected one of {', '.join(SWEEPS)})")
    return SWEEPS[name][0](density_scale)


def _fmt(key: str, v) -> str:
    if v is None:
        return "–"
    if key.endswith("_ci95"):
        return f"{100 * v[0]:.1f}–{100 * v[1]:.1f}%"
    if key == "calc_time_ms":
        return f"{v['median']:.2f} / {v['p99']:.2f}" if v.get("median") is not None else "–"
    if key.endswith("_rate") or key == "path_efficiency":
        return f"{100 * v:.1f}%"
    if key.endswith("_m"):
        return f"{v:.1f} m"
    if key.endswith("_s"):
        return f"{v:.1f} s"
    return f"{v:.2f}"


HEADERS = {
    "success_rate": "success",
    "collision_rate": "collision",
    "uav_collision_rate": "of which UAV–UAV",
    "trapped_rate": "trapped",
    "path_efficiency": "path eff.",
    "mean_reward": "reward",
    "flight_distance_m": "flight dist.",
    "flight_time_s": "flight time",
    "calc_time_ms": "calc ms (med/p99)",
    "success_ci95": "success 95% CI",
    "collision_ci95": "collision 95% CI",
}


def markdown_table(report: dict, columns=ALL_COLUMNS) -> str:
    """Rows: one per condition and policy (policies of a condition side by side); columns:
    metrics."""
    head = ["scene", "density", "UAVs", "σ", "policy", "episodes"] + [HEADERS[c] for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in report["conditions"]:
        cells = [
            r["scene"],
            f"{r['density']:g}",
            str(r["uavs"]),
            f"{r['range_sigma']:g}",
            r["policy"],
            str(r["episodes"]),
        ]
        cells += [_fmt(c, r[c]) for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    per_policy = list(report["overall"].values())
    for o in per_policy:
        cells = ["**overall**", "", "", "", o["policy"], str(o["episodes"])] + [
            _fmt(c, o[c]) for c in columns
        ]
        lines.append("| " + " | ".join(cells) + " |")
    paired = [r for r in report["conditions"] if "vs" in r]
    if paired:
        lines += [
            "",
            "Paired on the same worlds (policy minus the first policy; 95% CI, paired bootstrap):",
            "",
            "| scene | density | UAVs | σ | policy | minus | success diff | 95% CI | "
            "collision diff | 95% CI |",
            "|" + "---|" * 10,
        ]
        rows = [
            (r["scene"], f"{r['density']:g}", str(r["uavs"]), f"{r['range_sigma']:g}", r)
            for r in paired
        ]
        rows += [("**overall**", "", "", "", o) for o in per_policy if "vs" in o]
        for scene, dens, uavs, noise, r in rows:
            v = r["vs"]
            cells = [scene, dens, uavs, noise, r["policy"], v["policy"], *_diff_cells(v)]
            lines.append("| " + " | ".join(cells) + " |")
    if report.get("pairs"):
        lines += [
            "",
            "Paired, every pair, all conditions pooled (policy minus the earlier one; 95% CI):",
            "",
            "| policy | minus | success diff | 95% CI | collision diff | 95% CI |",
            "|" + "---|" * 6,
        ]
        for v in report["pairs"]:
            lines.append("| " + " | ".join([v["policy"], v["minus"], *_diff_cells(v)]) + " |")
    return "\n".join(lines)


def _diff_cells(v: dict) -> list[str]:
    """A paired difference's cells: success and collision, each with its 95 % interval."""
    return [
        _signed(v["success_diff"]),
        _ci_pts(v["success_diff_ci95"]),
        _signed(v["collision_diff"]),
        _ci_pts(v["collision_diff_ci95"]),
    ]


def _signed(v: float) -> str:
    return f"{100 * v:+.1f} pts"


def _ci_pts(v) -> str:
    return "–" if v is None else f"[{100 * v[0]:+.1f}, {100 * v[1]:+.1f}]"
