"""The paper's density axis (mardpg_sim.density): the map, old worlds, passability, bad input."""

import hashlib
import json

import numpy as np
import pytest

from mardpg_sim.density import (
    CALIBRATION_TARGETS,
    CALIBRATION_VOLUMES,
    DENSITY_RANGES,
    PAPER_KNOTS,
    calibrate,
    check_density,
    crossing,
    volume_fraction,
)


def test_the_map_is_strictly_increasing_from_zero_to_the_top_of_the_range():
    xs, ys = np.array(PAPER_KNOTS).T
    assert xs[0] == 0.0 and ys[0] == 0.0 and xs[-1] == DENSITY_RANGES["paper"][1]
    assert np.all(np.diff(xs) > 0) and np.all(np.diff(ys) > 0)
    grid = np.linspace(0.0, 0.5, 101)
    v = np.array([volume_fraction(d) for d in grid])
    assert np.all(np.diff(v) > 0)
    assert np.all((v >= 0.0) & (v <= DENSITY_RANGES["volume"][1]))
    # the calibrated knots are on the map, and the volume scale is the identity
    for paper, vol in PAPER_KNOTS:
        assert volume_fraction(paper) == pytest.approx(vol)
    assert [volume_fraction(d, "volume") for d in (0.0, 0.13, 0.5)] == [0.0, 0.13, 0.5]


def test_crossing_is_where_the_monotone_curve_falls_to_the_target():
    vols = [0.1, 0.12, 0.14, 0.16]
    assert crossing(vols, [0.95, 0.90, 0.80, 0.70], 0.85) == pytest.approx(0.13)
    # a bump up is flattened (more obstacles never help): the first fall decides
    assert crossing(vols, [0.95, 0.80, 0.85, 0.70], 0.82) == pytest.approx(0.1 + 0.02 * 13 / 15)
    assert crossing(vols, [0.95, 0.90, 0.80, 0.70], 0.99) == 0.1
    assert crossing(vols, [0.95, 0.90, 0.80, 0.70], 0.5) == 0.16


# sha256 (first 16 hex) of each world's obstacles, starts and goals, measured on the generator
# before the paper axis existed (same seeds, same arguments, density as a volume fraction); the
# rings digest on numpy's AVX2 kernels (Makefile: NPY_DISABLE_CPU_FEATURES)
OLD_WORLDS = [
    ("pillars", 0.2, 5, 1000000, 92, "d921b25a893ac2bc"),
    ("cylinders", 0.1, 3, 1000001, 39, "f8d7b8757572b373"),
    ("forest", 0.3, 5, 1000002, 858, "267942a515c380dc"),
    ("rings", 0.2, 4, 7, 551, "b09c48afbf734854"),
]


def _world_hash(w) -> str:
    blob = json.dumps(
        {"obstacles": w.obstacles, "starts": w.starts.tolist(), "goals": w.goals.tolist()},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@pytest.mark.parametrize("scene, density, n, seed, count, digest", OLD_WORLDS)
def test_old_seeds_give_the_same_worlds_on_the_volume_scale(scene, density, n, seed, count, digest):
    pytest.importorskip("pybullet")
    from mardpg_sim.core import MultiUAVSim, SimConfig

    sim = MultiUAVSim(SimConfig(scene=scene, density=density, density_scale="volume", uavs=n))
    try:
        sim.reset(seed)
        assert len(sim.world.obstacles) == count
        assert _world_hash(sim.world) == digest
    finally:
        sim.close()


def test_a_paper_world_is_the_volume_world_at_the_mapped_fraction():
    pytest.importorskip("pybullet")
    from mardpg_sim.core import MultiUAVSim, SimConfig

    paper = MultiUAVSim(SimConfig(density=0.3, uavs=3))
    vol = MultiUAVSim(SimConfig(density=volume_fraction(0.3), density_scale="volume", uavs=3))
    try:
        paper.reset(1000005)
        vol.reset(1000005)
        assert _world_hash(paper.world) == _world_hash(vol.world)
        assert paper.world.density_measured == pytest.approx(volume_fraction(0.3), abs=0.005)
    finally:
        paper.close()
        vol.close()


def test_passability_at_paper_density_half_is_at_least_95_percent():
    pytest.importorskip("pybullet")
    from mardpg_sim.core import SimConfig
    from mardpg_sim.evaluation import eval_seeds
    from mardpg_sim.passability import passable_pairs

    ok, total = passable_pairs(SimConfig(scene="pillars", density=0.5, uavs=10), eval_seeds(0, 3))
    assert total == 30 and ok / total >= 0.95, (ok, total)
    # the volume scale at 0.5 is the closed world it always was
    ok_v, _ = passable_pairs(
        SimConfig(scene="pillars", density=0.5, density_scale="volume", uavs=10), eval_seeds(0, 1)
    )
    assert ok_v <= 5


@pytest.mark.parametrize(
    "density, scale, needle",
    [
        (0.7, "paper", "outside the paper density scale's range [0, 0.5]"),
        (-0.1, "paper", "outside the paper density scale's range [0, 0.5]"),
        (0.51, "volume", "outside the volume density scale's range [0, 0.5]"),
        (0.2, "voxels", "density scale must be one of paper, volume, got 'voxels'"),
    ],
)
def test_bad_density_or_scale_is_one_clear_error(density, scale, needle):
    with pytest.raises(ValueError) as e:
        check_density(density, scale)
    assert needle in str(e.value) and "\n" not in str(e.value)
    pytest.importorskip("pybullet")
    from mardpg_sim.core import SimConfig

    with pytest.raises(ValueError, match="density"):
        SimConfig(density=density, density_scale=scale)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--density", "0.9"], "--density 0.9 is outside the paper density scale's range [0, 0.5]"),
        (
            ["--density", "0.6", "--density-scale", "volume"],
            "volume density scale's range [0, 0.5]",
        ),
    ],
)
def test_cli_bad_density_is_one_line(argv, needle, capsys):
    from mardpg_nav.cli import main

    rc = main(["eval", "--policy", "greedy", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and needle in err[0], err


@pytest.mark.parametrize(
    "command",
    [
        ["eval", "--policy", "greedy"],
        ["demo"],
        ["hil", "--model", "m"],
        ["train"],
        ["bench", "sim"],
        ["bench", "train"],
    ],
)
def test_every_command_takes_the_scale_and_rejects_an_unknown_one(command, capsys):
    from mardpg_nav.cli import build_parser

    with pytest.raises(SystemExit) as e:
        build_parser().parse_args([*command, "--density-scale", "voxels"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--density-scale" in err and "'voxels'" in err and "'paper', 'volume'" in err
    args = build_parser().parse_args([*command, "--density-scale", "volume"])
    assert args.density_scale == "volume"


def test_eval_json_records_the_scale_the_density_and_the_measured_fraction(tmp_path):
    pytest.importorskip("pybullet")
    from mardpg_nav.cli import main

    out = tmp_path / "r.json"
    rc = main(
        [
            "eval",
            "--policy",
            "greedy",
            "--density",
            "0.5",
            "--uavs",
            "2",
            "--episodes",
            "2",
            "--max-steps",
            "5",
            "--workers",
            "1",
            "--json",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    rep = json.loads(out.read_text())
    (cond,) = rep["conditions"]
    assert (cond["density"], cond["density_scale"]) == (0.5, "paper")
    assert cond["volume_fraction"] == pytest.approx(volume_fraction(0.5), abs=0.005)
    assert rep["meta"]["density_scale"] == "paper"


def test_runs_saved_before_the_paper_axis_load_on_the_volume_scale():
    from mardpg_train.config import TrainConfig

    old = TrainConfig(density=0.2).to_dict()
    del old["density_scale"]
    assert TrainConfig.from_dict(old).density_scale == "volume"
    assert TrainConfig.from_dict(TrainConfig().to_dict()).density_scale == "paper"
    assert TrainConfig().sim_config().density_scale == "paper"
    with pytest.raises(ValueError, match="paper density scale"):
        TrainConfig(density=0.7).validate()


@pytest.mark.slow
def test_a_fresh_small_calibration_agrees_with_the_constant_map():
    """ORCA-3D on 20 fresh worlds per grid point (not the calibration's seeds): each knot
    within 0.02 of the constant (the 100-episode knots move by about that much between
    seed sets; a knot from a broken generator or ORCA-3D moves far more)."""
    pytest.importorskip("rvo23d")
    curve, knots = calibrate(episodes=20, seed=11)
    assert [c["volume"] for c in curve] == list(CALIBRATION_VOLUMES)
    const = dict(PAPER_KNOTS)
    for (paper, _target), (p2, vol) in zip(CALIBRATION_TARGETS, knots, strict=True):
        assert p2 == paper
        assert abs(vol - const[paper]) <= 0.02, (paper, vol, const[paper], curve)


def test_sweeps_carry_the_scale_and_table1_sits_at_paper_03():
    from mardpg_sim.sweeps import sweep_conditions

    paper, vol = sweep_conditions("table1"), sweep_conditions("table1", "volume")
    assert {(c.density, c.density_scale) for c in paper} == {(0.3, "paper")}
    assert {(c.density, c.density_scale) for c in vol} == {(0.2, "volume")}
    t2 = sweep_conditions("table2", "volume")
    assert [(c.density, c.uavs, c.density_scale) for c in t2] == [
        (0.1, 5, "volume"),
        (0.1, 10, "volume"),
        (0.5, 5, "volume"),
        (0.5, 10, "volume"),
    ]
