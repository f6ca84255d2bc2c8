"""Pinocchio oracle for the 3-TTRS: a kinematic tree closed by nine point constraints.

Independent of ttrs_jax's dynamics: the rigid bodies are described by masses, centres of mass and
inertia tensors (any object with the fields of ``ttrs_jax.rigid_bodies.RigidBodyInertias``), the
tree dynamics come from Pinocchio's RNEA, the closure from frame Jacobians.

Tree (15 dofs): per chain i, PrismaticUnaligned(n_i) from the universe at R e_i (horizontal
slider m_i), PrismaticUnaligned(k) (vertical slider m_{i+3}), RevoluteUnaligned(n_i) (the rod,
lhat_i = -cos u_i e_i + sin u_i k, its tip A_i = C_i + l lhat_i); the platform with the payload on
a free flyer from the universe. Closure: rod tip A_i == platform point p_i (3 scalars per chain).

    tau = rnea(q, v, a) = S^T Q + Jc^T f

The nine passive rows (3 revolute + 6 free flyer) give the constraint forces f, then
Q = tau_act - Jc_act^T f.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin


class BodyInertias(NamedTuple):
    """Rigid-body description, same fields as ``ttrs_jax.rigid_bodies.RigidBodyInertias``.

    rod_mass [] kg; rod_com [] m, distance of the rod COM from C_i along the rod;
    rod_inertia [3, 3] kg m^2 about the rod COM in the rod frame (x = lhat_i (C->A), y = n_i,
    z = x cross y); platform_mass [] kg, platform_com [3] m (platform frame, offset from o),
    platform_inertia [3, 3] about its COM in the platform frame; payload_mass, payload_com [3],
    payload_inertia [3, 3] likewise.
    """

    rod_mass: float
    rod_com: float
    rod_inertia: np.ndarray
    platform_mass: float
    platform_com: np.ndarray
    platform_inertia: np.ndarray
    payload_mass: float
    payload_com: np.ndarray
    payload_inertia: np.ndarray


def _geometry(robot):
    """Plain-numpy geometry: R, l, e_i, n_i rows [3, 3], platform points p_i rows [3, 3]."""
    d = np.asarray(robot.base_angles, dtype=float)
    dp = np.asarray(robot.platform_angles, dtype=float)
    r = float(robot.platform_radius)
    e = np.stack([np.cos(d), np.sin(d), np.zeros(3)], axis=1)
    n = np.stack([-np.sin(d), np.cos(d), np.zeros(3)], axis=1)
    p = np.stack([r * np.cos(dp), r * np.sin(dp), np.zeros(3)], axis=1)
    return float(robot.base_radius), float(robot.rod_length), e, n, p


def thin_bodies(robot) -> BodyInertias:
    """Slender uniform rods, a thin uniform triangular plate on the A_i, a point payload at o.

    Built here from first principles (not from the library) -- the rigid bodies the paper's lumped
    masses (eq. 8) stand for: rod inertia m_b l^2 / 12 about the two axes normal to it; plate
    second moment S = (M / 12) sum_i v_i v_i^T about its centroid, inertia tr(S) 1 - S.
    """
    _, length, _, _, p = _geometry(robot)
    m_b = float(robot.rod_mass)
    m_plat = float(robot.platform_mass)
    centroid = p.mean(axis=0)
    v = p - centroid
    second_moment = m_plat / 12.0 * v.T @ v
    return BodyInertias(
        rod_mass=m_b,
        rod_com=length / 2,
        rod_inertia=np.diag([0.0, 1.0, 1.0]) * m_b * length**2 / 12,
        platform_mass=m_plat,
        platform_com=centroid,
        platform_inertia=np.trace(second_moment) * np.eye(3) - second_moment,
        payload_mass=float(robot.payload_mass),
        payload_com=np.zeros(3),
        payload_inertia=np.zeros((3, 3)),
    )


def _inertia(mass, com, inertia):
    return pin.Inertia(float(mass), np.asarray(com, dtype=float), np.asarray(inertia, dtype=float))


class PinocchioTTRS:
    """Pinocchio tree model of one 3-TTRS (``robot`` geometry, slider masses and g, ``bodies``)."""

    def __init__(self, robot, bodies):
        base_r, length, e, n, p = _geometry(robot)
        self.rod_length, self.e, self.n = length, e, n
        k = np.array([0.0, 0.0, 1.0])
        model = pin.Model()
        model.gravity = pin.Motion(np.array([0.0, 0.0, -float(robot.gravity)]), np.zeros(3))
        m_h = np.asarray(robot.horizontal_slider_masses, dtype=float)
        m_v = np.asarray(robot.vertical_slider_masses, dtype=float)
        self.horizontal, self.vertical, self.revolute, self.tips, self.points = [], [], [], [], []
        for i in range(3):
            jh = model.addJoint(
                0,
                pin.JointModelPrismaticUnaligned(n[i]),
                pin.SE3(np.eye(3), base_r * e[i]),
                f"h{i}",
            )
            model.appendBodyToJoint(
                jh, _inertia(m_h[i], np.zeros(3), np.zeros((3, 3))), pin.SE3.Identity()
            )
            jv = model.addJoint(
                jh, pin.JointModelPrismaticUnaligned(k), pin.SE3.Identity(), f"v{i}"
            )
            model.appendBodyToJoint(
                jv, _inertia(m_v[i], np.zeros(3), np.zeros((3, 3))), pin.SE3.Identity()
            )
            ju = model.addJoint(
                jv, pin.JointModelRevoluteUnaligned(n[i]), pin.SE3.Identity(), f"u{i}"
            )
            # Joint frame of the rod is world-aligned at u = 0, where the rod frame has columns
            # x = lhat(0) = -e_i, y = n_i, z = x cross y = -k.
            rod_frame = np.stack([-e[i], n[i], -k], axis=1)
            model.appendBodyToJoint(
                ju,
                _inertia(
                    bodies.rod_mass,
                    float(bodies.rod_com) * rod_frame[:, 0],
                    rod_frame @ np.asarray(bodies.rod_inertia, dtype=float) @ rod_frame.T,
                ),
                pin.SE3.Identity(),
            )
            self.horizontal.append(jh)
            self.vertical.append(jv)
            self.revolute.append(ju)
        jp = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "platform")
        body = _inertia(
            bodies.platform_mass, bodies.platform_com, bodies.platform_inertia
        ) + _inertia(bodies.payload_mass, bodies.payload_com, bodies.payload_inertia)
        model.appendBodyToJoint(jp, body, pin.SE3.Identity())
        self.platform = jp
        for i in range(3):
            self.tips.append(
                model.addFrame(
                    pin.Frame(
                        f"tip{i}",
                        self.revolute[i],
                        pin.SE3(np.eye(3), -length * e[i]),
                        pin.FrameType.OP_FRAME,
                    )
                )
            )
            self.points.append(
                model.addFrame(
                    pin.Frame(f"point{i}", jp, pin.SE3(np.eye(3), p[i]), pin.FrameType.OP_FRAME)
                )
            )
        self.model, self.data = model, model.createData()
        idx_v = [model.joints[j].idx_v for j in self.horizontal + self.vertical]
        self.actuated = np.array(idx_v)
        ff = model.joints[jp].idx_v
        self.passive = np.array(
            [model.joints[j].idx_v for j in self.revolute] + list(range(ff, ff + 6))
        )

    def state(self, joints, joint_velocities, joint_accelerations, pose, pose_dot, pose_ddot):
        """Pinocchio (q [nq], v [15], a [15]) from the nine chain coordinates (q1..q6, u1..u3) and
        their rates, and the platform pose (X, Y, Z, psi, theta, phi; R = Rz Ry Rx) with its rates.

        Free flyer: q = (o, quaternion x y z w), v = body twist (R^T do, R^T omega), a = d/dt of
        the body twist: (R^T ddo - omega_b x v_lin, R^T eps). omega and eps from Pinocchio's rpy
        Jacobians (roll = phi, pitch = theta, yaw = psi), not from the library.
        """
        model = self.model
        q, v, a = pin.neutral(model), np.zeros(model.nv), np.zeros(model.nv)
        chain = self.horizontal + self.vertical + self.revolute
        for j, jid in enumerate(chain):
            iq, iv = model.joints[jid].idx_q, model.joints[jid].idx_v
            q[iq], v[iv], a[iv] = joints[j], joint_velocities[j], joint_accelerations[j]
        pose, pose_dot, pose_ddot = (
            np.asarray(x, dtype=float) for x in (pose, pose_dot, pose_ddot)
        )
        rpy, rpy_d, rpy_dd = pose[5:2:-1], pose_dot[5:2:-1], pose_ddot[5:2:-1]
        rot = pin.rpy.rpyToMatrix(rpy)
        jac = pin.rpy.computeRpyJacobian(rpy, pin.ReferenceFrame.WORLD)
        jac_dot = pin.rpy.computeRpyJacobianTimeDerivative(rpy, rpy_d, pin.ReferenceFrame.WORLD)
        omega, eps = jac @ rpy_d, jac @ rpy_dd + jac_dot @ rpy_d
        jp = model.joints[self.platform]
        q[jp.idx_q : jp.idx_q + 7] = pin.SE3ToXYZQUAT(pin.SE3(rot, pose[:3]))
        v_lin, omega_b = rot.T @ pose_dot[:3], rot.T @ omega
        v[jp.idx_v : jp.idx_v + 6] = np.concatenate([v_lin, omega_b])
        a[jp.idx_v : jp.idx_v + 6] = np.concatenate(
            [rot.T @ pose_ddot[:3] - np.cross(omega_b, v_lin), rot.T @ eps]
        )
        return q, v, a

    def closure(self, q, v, a):
        """Constraint residuals: positions [3, 3], velocities [3, 3], classical accelerations [3, 3]
        of (rod tip - platform point), and the constraint Jacobian Jc [9, 15] (world-aligned)."""
        model, data = self.model, self.data
        pin.forwardKinematics(model, data, q, v, a)
        pin.updateFramePlacements(model, data)
        pin.computeJointJacobians(model, data, q)
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        pos, vel, acc, jac = [], [], [], []
        for tip, point in zip(self.tips, self.points, strict=True):
            pos.append(data.oMf[tip].translation - data.oMf[point].translation)
            vel.append(
                pin.getFrameVelocity(model, data, tip, lwa).linear
                - pin.getFrameVelocity(model, data, point, lwa).linear
            )
            acc.append(
                pin.getFrameClassicalAcceleration(model, data, tip, lwa).linear
                - pin.getFrameClassicalAcceleration(model, data, point, lwa).linear
            )
            jac.append(
                pin.getFrameJacobian(model, data, tip, lwa)[:3]
                - pin.getFrameJacobian(model, data, point, lwa)[:3]
            )
        return np.array(pos), np.array(vel), np.array(acc), np.concatenate(jac)

    def actuator_forces(self, q, v, a):
        """Q [6] N (horizontal 1..3, vertical 1..3) and constraint forces f [9] N from RNEA."""
        tau = pin.rnea(self.model, self.data, q, v, a)
        *_, jac = self.closure(q, v, a)
        forces = np.linalg.solve(jac[:, self.passive].T, tau[self.passive])
        return tau[self.actuated] - jac[:, self.actuated].T @ forces, forces
