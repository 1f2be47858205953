"""The pytrees that flow through the simulator.

One dataclass mechanism throughout: frozen ``dataclasses`` registered with
``jax.tree_util.register_dataclass``. A field is a traced leaf unless its metadata says
``static``; ``Config`` is entirely static (hashable) and is passed to ``jax.jit`` as a static
argument, so changing it recompiles while changing ``Params`` never does.

Units: metres, seconds, radians. Shapes in the docstrings use ``M`` agents, ``NB`` boxes,
``NC`` cylinders, ``NE`` ellipsoids, ``T`` navigation ticks.
"""

from __future__ import annotations

import dataclasses

import jax


def pytree_dataclass(cls):
    """Frozen dataclass whose fields are pytree leaves (``static`` metadata makes them aux data)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def replace(obj, **changes):
    """``dataclasses.replace`` for our frozen pytrees."""
    return dataclasses.replace(obj, **changes)


@pytree_dataclass
class Params:
    """Differentiable gains of GO-Flock (paper appendix); every field is a float32 scalar.

    phi_n    inter-agent control gain φn (1/s)
    phi_g    agent-goal control gain φg (1/s, also the cap of eq. 3 in m/s)
    phi_o    agent-obstacle control gain φo (m/s)
    tau      desired inter-agent distance τ (m)
    sigma_s  agent-obstacle safety distance σs (m)
    beta     dead band β of eq. 2 (m); the paper gives no value, we use 0.3 m = τ/10
    phi_max  maximum flight speed φmax (m/s)
    delta    occupancy-grid obstacle inflation δ (m); enters perception only (stop-gradient)
    """

    phi_n: jax.Array
    phi_g: jax.Array
    phi_o: jax.Array
    tau: jax.Array
    sigma_s: jax.Array
    beta: jax.Array
    phi_max: jax.Array
    delta: jax.Array


PARAM_DEFAULTS = dict(
    phi_n=6.0, phi_g=6.0, phi_o=12.0, tau=3.0, sigma_s=1.5, beta=0.3, phi_max=2.0, delta=0.5
)


@pytree_dataclass
class World:
    """One scenario's geometry, padded to fixed capacities; masked-out primitives are ignored.

    box_center  f32[NB,3]  box centres
    box_size    f32[NB,3]  full edge lengths (x, y, z before yaw)
    box_yaw     f32[NB]    rotation about +z (rad)
    box_mask    bool[NB]
    cyl_center  f32[NC,2]  vertical cylinder axis (x, y)
    cyl_radius  f32[NC]
    cyl_z       f32[NC,2]  (zmin, zmax)
    cyl_mask    bool[NC]
    ell_center  f32[NE,3]
    ell_radii   f32[NE,3]  semi-axes (a, b, c), axis aligned
    ell_mask    bool[NE]
    bounds      f32[2,3]   [[xmin, ymin, zmin], [xmax, ymax, zmax]] of the flight volume
    starts      f32[M,3]   start position of each drone
    goal        f32[3]     common goal g
    """

    box_center: jax.Array
    box_size: jax.Array
    box_yaw: jax.Array
    box_mask: jax.Array
    cyl_center: jax.Array
    cyl_radius: jax.Array
    cyl_z: jax.Array
    cyl_mask: jax.Array
    ell_center: jax.Array
    ell_radii: jax.Array
    ell_mask: jax.Array
    bounds: jax.Array
    starts: jax.Array
    goal: jax.Array

    @property
    def n_agents(self) -> int:
        return self.starts.shape[-2]

    @property
    def capacity(self) -> tuple[int, int, int]:
        """(NB, NC, NE), the primitive capacities (of an unbatched or batched world)."""
        return (self.box_mask.shape[-1], self.cyl_mask.shape[-1], self.ell_mask.shape[-1])


@pytree_dataclass
class Percept:
    """Everything APF knows about the world, for one agent (paper, Perception Module).

    w1  f32[3]  target waypoint: farthest point of the planned path in line of sight
    w2  f32[3]  obstacle point nearest the agent
    w3  f32[3]  obstacle point nearest the segment agent→w1
    w4  f32[3]  point of the segment agent→w1 nearest w3
    goal_visible  bool[]  the goal is in line of sight (then eq. 3 attracts to g, not w1)

    Far-away placeholders (no obstacle sensed) make the repulsion terms exactly zero.
    """

    w1: jax.Array
    w2: jax.Array
    w3: jax.Array
    w4: jax.Array
    goal_visible: jax.Array


@pytree_dataclass
class Trajectory:
    """What one rollout records, once per navigation tick (T ticks).

    pos            f32[T,M,3]  positions after the tick
    vel            f32[T,M,3]  velocities after the tick
    active         bool[T]     the episode was still running during this tick
    min_interagent f32[T]      smallest distance between two drones' centres (m)
    min_obstacle   f32[T]      smallest signed distance of a drone centre to an obstacle (m)
    w1             f32[T,M,3]  each agent's target waypoint (for figures and debugging)
    planner_converged bool[]   the known-map wavefront reached its fixed point
    """

    pos: jax.Array
    vel: jax.Array
    active: jax.Array
    min_interagent: jax.Array
    min_obstacle: jax.Array
    w1: jax.Array
    planner_converged: jax.Array
