"""mardpg_core: the bottom layer, shared by the simulator and the aircraft. Pure numpy.

- :mod:`.spec`: the one observation/action spec and the one observation builder;
- :mod:`.frames`: simulator world frame (ENU) <-> MAVLink local NED, body FLU <-> FRD;
- :mod:`.primitives`: motion primitives rolled out with the spec's kinematics;
- :mod:`.planner`: memplan, the planner on the UAV's own remembered ray hits, and the
  safety shield built on it (``ShieldedPolicy``). They fly on the aircraft (``deploy/``,
  ``mardpg fly --planner memplan|--shield``) and in the evaluation (``mardpg eval --policy
  memplan``, ``+shield``), so they live below both.

Layers (an arrow is "imports"; ``tests/test_layers.py`` enforces it)::

    mardpg_nav (CLI) ──> every layer
    hil ──────────────> deploy, mardpg_sim, mardpg_core
    mardpg_train ─────> mardpg_sim, mardpg_core
    deploy ───────────> mardpg_core            (numpy, onnxruntime, pymavlink, pyserial)
    mardpg_sim ───────> mardpg_core            (+ pybullet)
    mardpg_core ──────> numpy only

The flight-critical code sits at the bottom rather than inside ``deploy/`` because the
simulator's evaluation flies the very same planner and shield, and the simulator must not
import the onboard runtime; nor can it live in ``mardpg_sim/``, which the aircraft does not
install. Nothing here imports pybullet, torch or onnxruntime.
"""
