"""B quadrotor bodies in one MuJoCo model, laid out for the step loop of :class:`sim.fly.QuadrotorBatch`.

:class:`MjBatch` builds the ``MjModel`` (:func:`sim.vehicle.build_mjcf`, or the four-site-actuator
model for one vehicle), disables the pipeline stages that compute nothing for it, and holds the
arrays every step shares: views into ``MjData`` (``qpos (B, 7)``, ``qvel (B, 6)``, the applied
wrench ``qfrc (B, 6)``, the bodies' attitude ``xmat (B, 3, 3)``) and component-major copies of
the true state (``qpos_cm (7, B)``, ``qvel_cm (6, B)``, ``R_cm (3, 3, B)``) that odometry, the
controller and the force computation read.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .vehicle import VehicleParams, build_mjcf, build_site_motor_mjcf

__all__ = ["MjBatch"]


class MjBatch:
    """The MuJoCo model and data of B vehicles (at the origin) and the step loop's arrays.

    Args:
        params: the vehicle. B: number of vehicles. world, physical: the course obstacles (ghost
            or real contacts) for the MJCF. site_motors: the four-site-actuator model (B = 1).
        inertial, motor_scale: true mass/inertia/centre of mass and motor thrust scales of a
            disturbance (``None``: nominal), as :func:`sim.vehicle.build_mjcf` takes them.

    Attributes: ``model``, ``data``; the views ``qpos, qvel, qfrc, xmat`` and ``qfrc_lin_cm
    (3, B)`` (the force rows of ``qfrc``); the copies ``qpos_cm, qvel_cm, R_cm`` refreshed by
    :meth:`refresh_cm`, and ``prev_qpos (B, 7)``: a view of ``qpos_cm``, so the state at the
    start of the current step.
    """

    def __init__(
        self,
        params: VehicleParams,
        B: int,
        world=None,
        physical: bool = False,
        site_motors: bool = False,
        inertial=None,
        motor_scale=None,
    ):
        zeros = np.zeros((B, 3))
        xml = (
            build_site_motor_mjcf(params, zeros[0], world, physical, inertial=inertial, motor_scale=motor_scale)
            if site_motors
            else build_mjcf(params, zeros, world, physical, inertial=inertial)
        )
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.qpos = self.data.qpos.reshape(B, 7)
        self.qvel = self.data.qvel.reshape(B, 6)
        self.qfrc = self.data.qfrc_applied.reshape(B, 6)
        self.xmat = self.data.xmat[1:].reshape(B, 3, 3)  # vehicle bodies are 1..B
        self._disable_unused_stages(physical)
        # component-major copies of the true state, refreshed after each mj_step1 (hot path)
        self.qpos_cm, self.qvel_cm = np.empty((7, B)), np.empty((6, B))
        self.R_cm = np.empty((3, 3, B))
        self.prev_qpos = self.qpos_cm.T  # state at the start of the current step (a view)
        self.qfrc_lin_cm = self.qfrc[:, :3].T

    def _disable_unused_stages(self, physical: bool) -> None:
        """Skip MuJoCo pipeline stages that compute nothing for this model (same physics): the
        constraint solver without contacts/equalities/limits, and damping terms (passive
        dampers, implicit Euler damping) when no dof is damped."""
        m, bits = self.model, mujoco.mjtDisableBit
        flags = 0
        if (
            not physical
            and m.neq == 0
            and m.ntendon == 0
            and not m.jnt_limited.any()
            and (m.opt.disableflags & bits.mjDSBL_CONTACT or m.ngeom == 0)
        ):
            flags |= bits.mjDSBL_CONSTRAINT
        if not m.dof_damping.any() and m.ntendon == 0:
            flags |= bits.mjDSBL_DAMPER | bits.mjDSBL_EULERDAMP
        m.opt.disableflags |= int(flags)

    def place(self, pos: np.ndarray, quat: np.ndarray, vel: np.ndarray, omega: np.ndarray) -> None:
        """Reset the data and put the vehicles in the true state ``pos, vel (B, 3)``, unit
        ``quat (B, 4)`` (w, x, y, z), body rates ``omega (B, 3)``; kinematics computed."""
        mujoco.mj_resetData(self.model, self.data)
        self.qpos[:, :3], self.qpos[:, 3:] = pos, quat
        self.qvel[:, :3], self.qvel[:, 3:] = vel, omega
        mujoco.mj_forward(self.model, self.data)

    def state_dict(self) -> dict:
        """MuJoCo's integration state (``mj_getState``: time, qpos, qvel, act, warm start, controls,
        applied forces) and the component-major copies, as copies."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        copies = {"qpos_cm": self.qpos_cm.copy(), "qvel_cm": self.qvel_cm.copy(), "R_cm": self.R_cm.copy()}
        return {"integration": state, **copies}

    def load_state_dict(self, state: dict) -> None:
        """Back to a :meth:`state_dict` (in place: the views stay valid); ValueError if it is of
        another model."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        integration = np.ascontiguousarray(state["integration"], dtype=np.float64)
        if integration.shape != (mujoco.mj_stateSize(self.model, spec),):
            raise ValueError(f"a MuJoCo state of shape {integration.shape} does not fit this model")
        mujoco.mj_setState(self.model, self.data, integration, spec)
        for name in ("qpos_cm", "qvel_cm", "R_cm"):
            np.copyto(getattr(self, name), state[name])

    def refresh_cm(self) -> None:
        """Component-major copies of qpos, qvel and the true attitude (after mj_step1)."""
        np.copyto(self.qpos_cm, self.qpos.T)
        self.refresh_motion_cm()

    def refresh_motion_cm(self) -> None:
        """Component-major copies of qvel and the true attitude only (a substep's mj_step1)."""
        np.copyto(self.qvel_cm, self.qvel.T)
        np.copyto(self.R_cm, self.xmat.transpose(1, 2, 0))
