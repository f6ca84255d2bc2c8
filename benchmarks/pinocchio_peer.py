# ruff: noqa: E501  (benchmark scripts: long lines)
"""Pinocchio peer: a general rigid-body engine, called once per sample, as a user might otherwise do.

    python benchmarks/pinocchio_peer.py [N]      # checks against ttrs_jax, prints evals/s

The model is the test suite's Pinocchio oracle, reused (not copied) from
``tests/pinocchio_model.py`` (the ``tests`` folder is put on ``sys.path``): an open kinematic
tree (per chain two prismatic sliders and the revolute rod; the platform with the payload on a
free flyer) with the rigid bodies that the lumped masses stand for (``thin_bodies``: slender
rods, thin triangular plate, point payload), closed by nine point constraints. Per sample:
build Pinocchio's (q, v, a) from the nine chain coordinates and the pose rates
(``PinocchioTTRS.state``), run RNEA, forward kinematics and the frame Jacobians of the rod tips
and platform points, and solve the 9 x 9 passive system for the constraint forces
(``PinocchioTTRS.actuator_forces``). Pinocchio has no closed-loop inverse kinematics for this
mechanism, so the joint coordinates, velocities and accelerations come from
``ttrs_jax.kinematics.joint_kinematics`` (vmapped, computed once before timing and **not
timed**): the rate is therefore an upper bound for the full pose-level pipeline in Pinocchio.
``rnea_only`` times the bare ``pin.rnea`` call per sample (no closure), a bound on any
per-sample use of the engine from Python.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))  # tests/pinocchio_model.py: the Pinocchio oracle

from bench_common import best_time  # noqa: E402


def available() -> bool:
    try:
        import pinocchio  # noqa: F401
    except ImportError:
        return False
    return True


def joint_states(robot, poses, pose_dots, pose_ddots):
    """Nine chain coordinates, velocities and accelerations [N, 9] each (NumPy), from ttrs_jax."""
    import jax

    from ttrs_jax.kinematics import joint_kinematics

    s = jax.jit(jax.vmap(joint_kinematics, (None, 0, 0, 0)))(robot, poses, pose_dots, pose_ddots)
    return tuple(np.asarray(x, dtype=np.float64) for x in (s.joints, s.joint_velocities, s.joint_accelerations))


class PinocchioPeer:
    """Per-sample Pinocchio inverse dynamics of ``robot`` (lumped model's equivalent bodies)."""

    def __init__(self, robot):
        from pinocchio_model import PinocchioTTRS, thin_bodies

        self.oracle = PinocchioTTRS(robot, thin_bodies(robot))

    def forces(self, states, poses, pose_dots, pose_ddots):
        """Q [N, 6] from the joint states (``joint_states``) and the pose samples [N, 6]."""
        oracle = self.oracle
        joints, velocities, accelerations = states
        out = np.empty((len(poses), 6))
        for i in range(len(poses)):
            q, v, a = oracle.state(joints[i], velocities[i], accelerations[i], poses[i], pose_dots[i], pose_ddots[i])
            out[i] = oracle.actuator_forces(q, v, a)[0]
        return out

    def rnea_inputs(self, states, poses, pose_dots, pose_ddots):
        """Pinocchio (q, v, a) per sample, for ``rnea_only``."""
        joints, velocities, accelerations = states
        return [self.oracle.state(joints[i], velocities[i], accelerations[i], poses[i], pose_dots[i], pose_ddots[i])
                for i in range(len(poses))]

    def rnea_only(self, qva):
        import pinocchio as pin

        model, data = self.oracle.model, self.oracle.data
        for q, v, a in qva:
            pin.rnea(model, data, q, v, a)


def measure(robot, poses, pose_dots, pose_ddots, reference):
    """Rates (evals/s) of the full per-sample pipeline and of bare RNEA, and max |Q - reference| [N]."""
    peer = PinocchioPeer(robot)
    states = joint_states(robot, poses, pose_dots, pose_ddots)
    q = peer.forces(states, poses, pose_dots, pose_ddots)
    n = len(poses)
    qva = peer.rnea_inputs(states, poses, pose_dots, pose_ddots)
    return {
        "pinocchio_per_sample": n / best_time(lambda: peer.forces(states, poses, pose_dots, pose_ddots), min_time=0.3),
        "pinocchio_rnea_only": n / best_time(lambda: peer.rnea_only(qva), min_time=0.3),
        "pinocchio_max_abs_diff": float(np.max(np.abs(q - reference))),
    }


def main():
    import jax

    jax.config.update("jax_enable_x64", True)
    from bench_common import random_samples

    import ttrs_jax as tj
    from ttrs_jax.batch import batch_inverse_dynamics

    n = int(float(sys.argv[1])) if len(sys.argv) > 1 else 1000
    robot = tj.paper_robot()
    poses, dots, ddots = random_samples(n)
    ref = batch_inverse_dynamics(robot, poses, dots, ddots)
    r = measure(robot, poses, dots, ddots, ref)
    print(f"N = {n}: Pinocchio per sample {r['pinocchio_per_sample']:.0f} evals/s, bare RNEA "
          f"{r['pinocchio_rnea_only']:.0f} evals/s, max |Q - ttrs_jax| = {r['pinocchio_max_abs_diff']:.1e} N")


if __name__ == "__main__":
    main()
