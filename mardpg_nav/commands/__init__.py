"""The ``mardpg`` subcommands, one module each, and the options they share."""


def add_density_scale(parser, note: str = "") -> None:
    """``--density-scale paper|volume`` (default paper), the same on every command."""
    from mardpg_sim.density import DENSITY_SCALES

    parser.add_argument(
        "--density-scale",
        choices=DENSITY_SCALES,
        default="paper",
        help="paper: the paper's density axis, calibrated on ORCA-3D (docs/SIMULATOR.md); "
        "volume: the literal occupied volume fraction" + note,
    )
