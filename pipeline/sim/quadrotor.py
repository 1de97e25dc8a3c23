"""A quadrotor rigid body in pybullet and its onboard cascaded controller.

The body is a pybullet multibody with the drone's mass and inertia. Four rotors in an X
layout make thrust and drag torque; their thrust follows the commanded thrust with a
first-order lag. The controller turns (forward speed, yaw rate) set points into a desired
acceleration (velocity loop, altitude hold), a desired attitude and thrust (geometric
controller on SO(3), Lee et al. 2010), then rotor thrusts through the mixer.

pybullet integrates at physics_hz; the controller runs at control_hz and its rotor forces
are held over the physics sub-steps in between (pybullet's numSubSteps), which keeps a step
cheap: the camera, not the physics, is the cost to design around.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

GRAVITY = 9.81


@dataclass(frozen=True)
class QuadrotorParams:
    mass: float = 0.5  # kg
    inertia: tuple[float, float, float] = (2.5e-3, 2.5e-3, 4.5e-3)  # kg m^2, body axes
    arm: float = 0.12  # m, centre to rotor
    radius: float = 0.15  # m, collision sphere
    max_rotor_thrust: float = 2.8  # N per rotor: thrust-to-weight about 2.3
    torque_ratio: float = 0.016  # m, rotor drag torque per newton of thrust
    motor_tau: float = 0.03  # s, first-order lag of rotor thrust
    linear_drag: float = 0.05  # N per m/s
    # Controller gains.
    k_vel: float = 3.0  # 1/s, horizontal velocity loop
    k_alt: float = 6.0  # 1/s^2, altitude
    k_alt_d: float = 4.5  # 1/s, vertical damping
    max_accel: float = 4.0  # m/s^2, horizontal
    k_att: float = 120.0  # 1/s^2, attitude (times inertia)
    k_rate: float = 18.0  # 1/s, body rate (times inertia)
    k_yaw: float = 30.0
    k_yaw_rate: float = 9.0


class Quadrotor:
    """One drone in one pybullet client."""

    def __init__(self, client: int, params: QuadrotorParams, control_hz: int) -> None:
        self.client = client
        self.params = params
        self.dt = 1.0 / control_hz
        collision = p.createCollisionShape(p.GEOM_SPHERE, radius=params.radius, physicsClientId=client)
        # No visual shape: the drone never appears in its own camera.
        self.body = p.createMultiBody(params.mass, collision, -1, [0, 0, 1], physicsClientId=client)
        p.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0,
                         localInertiaDiagonal=list(params.inertia), physicsClientId=client)
        # Mixer for an X layout: [thrust, tau_x, tau_y, tau_z] = M @ rotor thrusts.
        a = params.arm / math.sqrt(2)
        xy = np.array([[a, -a], [-a, -a], [-a, a], [a, a]])  # front-right, back-right, back-left, front-left
        spin = np.array([1.0, -1.0, 1.0, -1.0])  # rotor drag torque sign about +z
        self.mixer = np.stack([np.ones(4), xy[:, 1], -xy[:, 0], spin * params.torque_ratio])
        self.mixer_inv = np.linalg.inv(self.mixer)
        self.motor_alpha = 1.0 - math.exp(-self.dt / params.motor_tau)
        self.reset(np.zeros(3), 0.0)

    def reset(self, position: np.ndarray, yaw: float) -> None:
        quat = p.getQuaternionFromEuler([0.0, 0.0, yaw])
        p.resetBasePositionAndOrientation(self.body, list(position), quat, physicsClientId=self.client)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self.rotor_thrust = np.full(4, self.params.mass * GRAVITY / 4)
        self.yaw_ref = yaw
        self.altitude_ref = float(position[2])
        self.motors_on = True

    def control(self, forward_speed: float, yaw_rate: float) -> None:
        """One control period: set points -> rotor thrusts, held until the next period.

        Written with plain floats: numpy's overhead on 3-vectors would cost more than the physics.
        """
        prm = self.params
        c = self.client
        pos, quat = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        vel, omega = p.getBaseVelocity(self.body, physicsClientId=c)
        r = p.getMatrixFromQuaternion(quat)  # row-major body-to-world rotation
        self.yaw_ref = math.remainder(self.yaw_ref + yaw_rate * self.dt, 2 * math.pi)
        cy, sy = math.cos(self.yaw_ref), math.sin(self.yaw_ref)
        # Velocity loop and altitude hold -> desired acceleration -> desired force (world).
        ax = prm.k_vel * (forward_speed * cy - vel[0])
        ay = prm.k_vel * (forward_speed * sy - vel[1])
        norm = math.hypot(ax, ay)
        if norm > prm.max_accel:
            ax, ay = ax * prm.max_accel / norm, ay * prm.max_accel / norm
        az = prm.k_alt * (self.altitude_ref - pos[2]) - prm.k_alt_d * vel[2]
        fx = prm.mass * ax + prm.linear_drag * vel[0]
        fy = prm.mass * ay + prm.linear_drag * vel[1]
        fz = prm.mass * (az + GRAVITY) + prm.linear_drag * vel[2]
        # Desired attitude: body z along the force, heading along yaw_ref.
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        b3 = (fx / fn, fy / fn, fz / fn)
        b2 = (-b3[2] * sy, b3[2] * cy, b3[0] * sy - b3[1] * cy)  # b3 x (cy, sy, 0)
        n2 = math.sqrt(b2[0] ** 2 + b2[1] ** 2 + b2[2] ** 2)
        b2 = (b2[0] / n2, b2[1] / n2, b2[2] / n2)
        b1 = (b2[1] * b3[2] - b2[2] * b3[1], b2[2] * b3[0] - b2[0] * b3[2], b2[0] * b3[1] - b2[1] * b3[0])
        rd = (b1[0], b2[0], b3[0], b1[1], b2[1], b3[1], b1[2], b2[2], b3[2])  # row-major
        # Attitude error e_R = vee(Rd^T R - R^T Rd) / 2 and body-rate error.
        def m(a, b, i, j):  # (a^T b)[i, j]
            return a[i] * b[j] + a[3 + i] * b[3 + j] + a[6 + i] * b[6 + j]
        ex = 0.5 * (m(rd, r, 2, 1) - m(r, rd, 2, 1))
        ey = 0.5 * (m(rd, r, 0, 2) - m(r, rd, 0, 2))
        ez = 0.5 * (m(rd, r, 1, 0) - m(r, rd, 1, 0))
        wx = r[0] * omega[0] + r[3] * omega[1] + r[6] * omega[2]
        wy = r[1] * omega[0] + r[4] * omega[1] + r[7] * omega[2]
        wz = r[2] * omega[0] + r[5] * omega[1] + r[8] * omega[2] - yaw_rate
        ix, iy, iz = prm.inertia
        tx = -ix * (prm.k_att * ex + prm.k_rate * wx)
        ty = -iy * (prm.k_att * ey + prm.k_rate * wy)
        tz = -iz * (prm.k_yaw * ez + prm.k_yaw_rate * wz)
        thrust = fx * r[2] + fy * r[5] + fz * r[8]
        if self.motors_on:
            thrust_cmd = np.clip(self.mixer_inv @ np.array([thrust, tx, ty, tz]), 0.0, prm.max_rotor_thrust)
        else:
            thrust_cmd = np.zeros(4)
        # First-order motor lag, exact over one control period.
        self.rotor_thrust += self.motor_alpha * (thrust_cmd - self.rotor_thrust)
        t, bx, by, bz = (self.mixer @ self.rotor_thrust).tolist()
        force = [r[2] * t - prm.linear_drag * vel[0], r[5] * t - prm.linear_drag * vel[1],
                 r[8] * t - prm.linear_drag * vel[2]]
        torque = [r[0] * bx + r[1] * by + r[2] * bz, r[3] * bx + r[4] * by + r[5] * bz,
                  r[6] * bx + r[7] * by + r[8] * bz]
        p.applyExternalForce(self.body, -1, force, pos, p.WORLD_FRAME, physicsClientId=c)
        p.applyExternalTorque(self.body, -1, torque, p.WORLD_FRAME, physicsClientId=c)
