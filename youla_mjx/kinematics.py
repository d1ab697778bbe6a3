"""The task's tip position from MJX site kinematics of the state, for any supported MJCF.

The cost of Section 4 scores where the ``tip`` site is in the x-z plane. It is computed from the state by
MuJoCo's own forward kinematics (``mjx.kinematics``: body poses from the joint positions, then the sites'
world positions), so any system with a ``tip`` site is a task, and an MJX true plant whose geometry is
scaled (``youla_mjx.plant.mjx_variants``) places its tip where that plant has it. For the cart-pole it equals
the closed form (p + L sin th, L cos th) to rounding (``tests/test_system.py``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from youla_mjx._mjx import allow_rank_promotion, mjx


@dataclasses.dataclass(frozen=True)
class Tip:
    """Where a site is, from the state: ``site`` the site's id, ``qpos_index`` the state entry of each qpos
    entry (x -> qpos, hinges and slides only, so every qpos entry is a state entry). Frozen and hashable
    (jit-static)."""

    site: int
    qpos_index: tuple[int, ...]

    def world(self, m, x):
        """The site's world position [m], shape ``x.shape[:-1] + (3,)``, for states ``x`` (..., n_x) of the
        ``mjx.Model`` ``m``."""
        flat = jnp.reshape(x, (-1, x.shape[-1]))
        index = jnp.asarray(self.qpos_index)

        def one(xi):
            data = mjx.make_data(m).replace(qpos=xi[index].astype(m.body_pos.dtype))
            with allow_rank_promotion():
                data = mjx.kinematics(m, data)
            return data.site_xpos[self.site].astype(x.dtype)

        return jnp.reshape(jax.vmap(one)(flat), x.shape[:-1] + (3,))

    def __call__(self, m, x):
        """The site's (x, z) position [m] in the task's plane, shape ``x.shape[:-1] + (2,)``."""
        return self.world(m, x)[..., jnp.array([0, 2])]


__all__ = ["Tip"]
