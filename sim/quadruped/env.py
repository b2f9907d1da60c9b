"""1024 ANYmal C on legged_gym terrain: Newton + MuJoCo Warp physics, Warp task kernels, torch views.

One Newton model holds every robot as its own world (replicated without spacing, so joint_q positions are terrain
coordinates) and one heightfield shared by all worlds. A policy step = joint targets -> ``decimation`` x (drive
torques, solver substep) (one CUDA graph on GPU) -> contact sensor -> post-step kernel (commands, rewards,
termination, curriculum, resets) -> masked FK and solver reset of the reset worlds -> observation kernel.
Implements ``sim.protocol.VecEnv``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field, fields

import numpy as np
import torch
import warp as wp

from sim.checks import finite, integers, non_negative, ordered_range, positive
from sim.env_base import WarpVecEnv
from sim.quadruped import kernels as K
from sim.quadruped.actuator_net import STATE_SIZE as ACTUATOR_STATE_SIZE
from sim.quadruped.actuator_net import actuator_net
from sim.quadruped.anymal import anymal_builder
from sim.quadruped.heightscan import HeightScanner
from sim.quadruped.terrain import Terrain, TerrainConfig, generate_terrain
from sim.quat import quat_rotate, quat_yaw
from sim.state_io import restore_inputs

# ANYmal C default joint angles [rad], legged_gym's order LF, RF, LH, RH x (HAA, HFE, KFE)
DEFAULT_JOINT_ANGLES = (0.0, 0.4, -0.8, 0.0, 0.4, -0.8, 0.0, -0.4, 0.8, 0.0, -0.4, 0.8)
# collision shapes kept from the URDF (index within one robot): all 13 of the base (box, the four side cylinders
# that give the shell its 0.32 m width, front/hind faces, handle), thigh boxes, shank tubes, foot spheres -- what
# termination, the collision penalty and air time need
BASE_SHAPES = tuple(range(13))
THIGH_SHAPES, SHANK_SHAPES, FOOT_SHAPES = (15, 23, 31, 39), (19, 27, 35, 43), (20, 28, 36, 44)
TRIMMED_BASE_SHAPES = (0, 5, 8)
"""The base's main box and its front and hind end boxes: the shell's length and height with 3 shapes of 13."""
COLLISION_SETS = {
    "full": BASE_SHAPES + THIGH_SHAPES + SHANK_SHAPES + FOOT_SHAPES,
    "trimmed": TRIMMED_BASE_SHAPES + THIGH_SHAPES + SHANK_SHAPES + FOOT_SHAPES,
}
"""The robot's shapes that collide with the terrain, per ``QuadrupedEnvConfig.collision_shapes`` (25 or 15)."""
CONDIMS = (1, 3)
FOOT_CONTACT_MODES = ("mujoco", "analytic", "feet_only")
"""How the feet touch the terrain (``QuadrupedEnvConfig.foot_contacts``)."""
SPAWN_MODES = ("middle", "tiles", "validation", "curriculum")
ACTUATORS = {"actuator_net": K.ACTUATOR_NET, "pd": K.ACTUATOR_PD, "dc_motor": K.ACTUATOR_DC_MOTOR}
CONES = ("elliptic", "pyramidal")
FRICTION_COMBINE = ("average", "max")
POSITIVE_FIELDS = (
    "episode_length_s",
    "sim_dt",
    "effort_limit",
    "saturation_effort",
    "velocity_limit",
    "action_scale",
    "clip_actions",
    "tracking_sigma",
    "resampling_time_s",
    "max_joint_speed",
    "max_base_speed",
    "impratio",
)
"""The ``QuadrupedEnvConfig`` fields that must be > 0, in the order ``QuadrupedEnvConfig.validate`` checks them."""
NON_NEGATIVE_FIELDS = (
    "kp",
    "kd",
    "noise_level",
    "push_interval_s",
    "max_push_vel",
    "terrain_friction",
    "command_vx",
    "command_vy",
    "command_yaw",
)
"""The drive gains, noise level, pushes, terrain friction and command ranges that must be >= 0, in checking order."""


@dataclass(kw_only=True)
class RewardScales:
    """legged_gym's ANYmal-C rough reward scales (multiplied by the policy dt inside the env)."""

    tracking_lin_vel: float = 1.0
    tracking_ang_vel: float = 0.5
    lin_vel_z: float = -2.0
    ang_vel_xy: float = -0.05
    torques: float = -1e-5
    dof_acc: float = -2.5e-7
    feet_air_time: float = 1.0
    collision: float = -1.0
    action_rate: float = -0.01


@dataclass(kw_only=True)
class ObservationScales:
    """legged_gym's ``normalization``: what the observation multiplies each quantity by, and its clip."""

    lin_vel: float = 2.0
    """Base linear velocity and the vx, vy commands."""
    ang_vel: float = 0.25
    """Base angular velocity and the yaw-rate command."""
    dof_vel: float = 0.05
    height_measurements: float = 5.0
    clip: float = 100.0
    """Every observation entry is clipped to +-clip."""


@dataclass(kw_only=True)
class ObservationNoise:
    """legged_gym's ``noise_scales``: half-widths of the uniform observation noise in physical units, before the
    observation scale (multiplied by ``noise_level``)."""

    dof_pos: float = 0.01
    """[rad]"""
    dof_vel: float = 1.5
    """[rad/s]"""
    lin_vel: float = 0.1
    """[m/s]"""
    ang_vel: float = 0.2
    """[rad/s]"""
    gravity: float = 0.05
    height_measurements: float = 0.1
    """[m]"""


@dataclass(kw_only=True)
class ResetRanges:
    """legged_gym's reset of an episode's start state (``reset_dofs`` / ``reset_root_states``)."""

    joint_scale: tuple[float, float] = (0.5, 1.5)
    """Joint angles = default angle x U(low, high), at rest."""
    xy: float = 1.0
    """Base position U(+-xy) [m] around the env origin, in x and y."""
    base_velocity: float = 0.5
    """Base linear [m/s] and angular [rad/s] velocities U(+-base_velocity)."""
    base_height: float = 0.6
    """Base height [m] above the highest terrain under the body."""


@dataclass(kw_only=True)
class QuadrupedEnvConfig:
    """legged_gym's ANYmal-C rough-terrain task as legged_gym runs it: the ANYdrive actuator network, friction
    averaged with a terrain of 1.0, a 25 m border; contacts as mjlab runs MuJoCo (elliptic cone, impratio 10)."""

    episode_length_s: float = 20.0
    sim_dt: float = 0.005
    """Physics step [s]."""
    decimation: int = 4
    """Physics steps per policy step (policy at 50 Hz)."""
    actuator: str = "actuator_net"
    """actuator_net: legged_gym's ANYdrive 3 LSTM (``use_actuator_network = True`` of its ANYmal C), explicit
    torques every substep, clipped as ``actuator_net_torque_speed`` says; pd: legged_gym's unused PD fallback
    with kp / kd (MuJoCo position actuators, implicit, clipped at effort_limit); dc_motor: Isaac Lab's simple
    ANYdrive 3 model (explicit PD each substep, limited by the torque-speed line through saturation_effort and
    velocity_limit; Isaac Lab uses it with Kp 40, Kd 5)."""
    kp: float = 80.0
    """PD stiffness [N m/rad] of the pd and dc_motor drives (the actuator net's is ~90)."""
    kd: float = 2.0
    """PD damping [N m s/rad] of the pd and dc_motor drives (the actuator net's is ~5)."""
    effort_limit: float = 80.0
    """Joint torque limit [N m] (the URDF's)."""
    saturation_effort: float = 120.0
    """DC-motor stall torque [N m] (ANYdrive 3, Isaac Lab)."""
    velocity_limit: float = 7.5
    """DC-motor no-load speed [rad/s] (the URDF's joint velocity limit)."""
    actuator_net_torque_speed: bool = True
    """Clip the actuator net's torque by the DC motor's torque-speed line (saturation_effort, velocity_limit), as
    Isaac Lab's ActuatorNetLSTM does; off: at +-effort_limit only, as legged_gym does. The net was trained on the
    drive's real speeds; off, a joint it drives beyond them can run away (hundreds of rad/s within a few policy
    steps, then non-finite states)."""
    action_scale: float = 0.5
    clip_actions: float = 100.0
    rewards: RewardScales = field(default_factory=RewardScales)
    obs_scales: ObservationScales = field(default_factory=ObservationScales)
    noise: ObservationNoise = field(default_factory=ObservationNoise)
    reset: ResetRanges = field(default_factory=ResetRanges)
    base_contact_force: float = 1.0
    """A base contact above this force [N] ends the episode (legged_gym's termination)."""
    collision_force: float = 0.1
    """A thigh or shank contact above this force [N] counts as a collision (penalised)."""
    foot_contact_force: float = 1.0
    """A foot is in contact above this vertical force [N] (air time)."""
    air_time_target: float = 0.5
    """Feet air time [s] the air-time reward pays for beyond (legged_gym: each step in the air over 0.5 s)."""
    min_command_norm: float = 0.2
    """Planar commands slower than this [m/s] become standing still."""
    tracking_sigma: float = 0.25
    only_positive_rewards: bool = True
    command_vx: float = 1.0
    """Commands vx ~ U(+-command_vx) [m/s]."""
    command_vy: float = 1.0
    command_yaw: float = 1.0
    """Yaw-rate command range [rad/s] when heading_command is off."""
    heading_command: bool = True
    """Yaw rate follows a random heading: clip(0.5 * heading error, +-1)."""
    resampling_time_s: float = 10.0
    noise_level: float = 1.0
    """Scales legged_gym's observation noise (0 disables it)."""
    friction_range: tuple[float, float] = (0.5, 1.25)
    """The robot's friction coefficient per env, U(low, high) (legged_gym)."""
    terrain_friction: float = 1.0
    """The terrain's friction coefficient (legged_gym's static and dynamic friction 1.0)."""
    friction_combine: str = "average"
    """How a foot's friction follows from the two materials: average (PhysX, as legged_gym runs it: a foot sees
    U(0.75, 1.125)) or max (MuJoCo's own rule)."""
    cone: str = "elliptic"
    """MuJoCo friction cone: elliptic (mjlab's quadruped setting; feet do not creep) or pyramidal (MuJoCo's
    default)."""
    impratio: float = 10.0
    """MuJoCo's frictional-to-normal impedance ratio (mjlab: 10; MuJoCo's default 1)."""
    added_mass_range: tuple[float, float] = (-5.0, 5.0)
    """Base mass change per env [kg]."""
    push_interval_s: float = 15.0
    """Push every robot this often (0 disables)."""
    max_push_vel: float = 1.0
    spawn: str = "middle"
    """middle: every robot starts at the centre of the whole terrain (the paper's training setting);
    tiles: at random tile centres; validation: env i at the centre of tile i mod (rows x types);
    curriculum: legged_gym's terrain curriculum (env i keeps column i // (N / types), starts at a random level
    0..curriculum_max_init_level and moves up or down a level at each reset, see ``K.Curriculum``)."""
    curriculum_max_init_level: int = 5
    """Highest start level of the curriculum (legged_gym's max_init_terrain_level)."""
    restore_keeps_command: bool = False
    """An episode restarted from a stored state (the ISB's restarts) keeps that state's velocity command until
    its first resample (resampling_time_s). Off: it gets a new command, as every legged_gym reset does. V's reward
    filter favours slow commands (a policy earns more on them early), so kept commands would skew the restarted
    episodes, and the states they add to V, towards slow commands (docs/RESULTS.md)."""
    random_initial_episode_length: bool = True
    """Start the first episodes at random points of their time limit (legged_gym's init_at_random_ep_len), so
    that time-outs and command resamples do not come all at once."""
    max_joint_speed: float = 100.0
    """A joint faster than this [rad/s] (13x the URDF's 7.5) means the solver diverged: the env is reset as
    non-finite, so a blown-up robot never stays in the batch until its time-out."""
    max_base_speed: float = 20.0
    """The same bound for the base's linear speed [m/s] (a 0.6 m fall reaches 3.4 m/s; pushes set 1 m/s)."""
    collision_shapes: str = "full"
    """Which robot shapes collide with the terrain (``COLLISION_SETS``): full (the URDF's 13 base shapes, the thighs,
    shanks and feet: 25) or trimmed (the base's box and end boxes for its 13: 15). Terrain contacts are most of the
    physics' time (issue 47); trimmed is an option to measure (``apps.bench.quadruped --variants``), not the
    default until a Vanilla run validates within Table I's band."""
    body_condim: int = 3
    """MuJoCo's contact dimensionality for the terrain contacts of every shape but the feet: 3 (sliding friction,
    MuJoCo's default) or 1 (frictionless, as mjlab's non-foot geoms: fewer constraint rows). With 1 the terrain
    takes condim 1 and the feet keep 3 (a contact takes the larger of its two geoms')."""
    foot_contacts: str = "mujoco"
    """How the feet touch the terrain: mujoco (MuJoCo Warp's height-field collision, GJK / EPA on every cell's
    prism under a foot, as for every other shape) or analytic (``sim.quadruped.foot_contacts``: each foot's
    contact in closed form, MuJoCo's to 1e-6 m; the other shapes through Newton's collision pipeline, the solver
    taking Newton's contacts) or feet_only (the feet's closed-form contacts alone: no other shape is held up by
    the terrain, and those that reach into it count as touching it for the termination and the collision
    penalty, as in MuJoCo Playground's feet-only rough-terrain models). Options to measure (issue 47), not the
    default until a Vanilla run validates within Table I's band."""
    solver_iterations: int = 10
    ls_iterations: int = 10
    njmax: int = 400
    """Constraint rows per world."""
    nconmax: int = 128
    """Contacts per world."""
    terrain: TerrainConfig = field(default_factory=TerrainConfig)

    def validate(self) -> None:
        p = "env."
        positive(self, *POSITIVE_FIELDS, prefix=p)
        non_negative(self, *NON_NEGATIVE_FIELDS, prefix=p)
        finite(self.rewards, *(f.name for f in fields(self.rewards)), prefix=p + "rewards.")
        positive(self.obs_scales, *(f.name for f in fields(self.obs_scales)), prefix=p + "obs_scales.")
        non_negative(self.noise, *(f.name for f in fields(self.noise)), prefix=p + "noise.")
        ordered_range(self.reset, "joint_scale", prefix=p + "reset.", low=0.0)
        non_negative(self.reset, "xy", "base_velocity", prefix=p + "reset.")
        positive(self.reset, "base_height", prefix=p + "reset.")
        non_negative(self, "base_contact_force", "collision_force", "foot_contact_force", prefix=p)
        non_negative(self, "air_time_target", "min_command_norm", prefix=p)
        integers(self, "decimation", "solver_iterations", "ls_iterations", "njmax", "nconmax", prefix=p)
        integers(self, "curriculum_max_init_level", minimum=0, prefix=p)
        ordered_range(self, "friction_range", prefix=p, low=0.0)
        ordered_range(self, "added_mass_range", prefix=p)
        if self.actuator not in ACTUATORS:
            raise ValueError(f"actuator must be one of {tuple(ACTUATORS)}, got {self.actuator!r}")
        if self.cone not in CONES:
            raise ValueError(f"cone must be one of {CONES}, got {self.cone!r}")
        if self.collision_shapes not in COLLISION_SETS:
            raise ValueError(
                f"collision_shapes must be one of {tuple(COLLISION_SETS)}, got {self.collision_shapes!r}"
            )
        if self.body_condim not in CONDIMS:
            raise ValueError(f"body_condim must be one of {CONDIMS}, got {self.body_condim}")
        if self.foot_contacts not in FOOT_CONTACT_MODES:
            raise ValueError(f"foot_contacts must be one of {FOOT_CONTACT_MODES}, got {self.foot_contacts!r}")
        if self.friction_combine not in FRICTION_COMBINE:
            raise ValueError(
                f"friction_combine must be one of {FRICTION_COMBINE}, got {self.friction_combine!r}"
            )
        if self.spawn not in SPAWN_MODES:
            raise ValueError(f"spawn must be one of {SPAWN_MODES}, got {self.spawn!r}")
        self.terrain.validate()


class QuadrupedEnv(WarpVecEnv):
    """``num_envs`` ANYmal C robots; tensors as in ``WarpVecEnv``: ``obs`` (N, 235), ``actions`` (N, 12) joint
    targets relative to the default angles (before ``action_scale``); ``outcome`` codes 1 base contact,
    2 time-out, 4 non-finite or diverged state reset;
    ``reward_terms`` (N, 9) the scaled terms of the last step (``sim.quadruped.kernels.REWARD_TERMS``).
    """

    num_obs = K.NUM_OBS
    num_actions = K.NUM_JOINTS
    state_dim = K.STATE_DIM
    reward_term_names = K.REWARD_TERMS
    graph_safe_step = True
    """``step`` needs no host work (its counters live on the device): a CUDA graph may record many steps."""

    def __init__(
        self,
        cfg: QuadrupedEnvConfig,
        num_envs: int,
        device: str = "cpu",
        seed: int | tuple[int, ...] = 0,
        terrain: Terrain | None = None,
    ):
        """``seed``: one seed, or a tuple of R seeds for R equal blocks of envs, block k drawn like an env of
        num_envs / R envs with seed k (the runs of ``learn.pack`` share one batched env)."""
        import newton

        cfg.validate()
        self.cfg = cfg
        self._init_device(num_envs, device, cfg.episode_length_s, cfg.sim_dt * cfg.decimation)
        self.terrain = terrain if terrain is not None else generate_terrain(cfg.terrain)
        self.block_size, self._draws = self._draw(seed)
        with wp.ScopedDevice(self._wp_device):
            self.model = self._build_model(newton)
            self._make_solver(newton)
            self._allocate()
        self._graph = None
        self._push_every = int(round(cfg.push_interval_s / self.policy_dt)) if cfg.push_interval_s > 0 else 0
        self.reset()

    # --- construction -------------------------------------------------------------------------------------------
    def _draw(self, seed: int | tuple[int, ...]) -> tuple[int, dict]:
        """Every random draw of the env's construction, per block of envs (``WarpVecEnv._seed_blocks``) in the
        order an env of the block's size draws them from ``default_rng(seed)``: robot friction, base mass
        changes, curriculum start levels, the per-env Warp RNG seeds, and the generator of the random first
        episode lengths."""
        seeds, block = self._seed_blocks(seed)
        cfg = self.cfg
        top = min(cfg.curriculum_max_init_level, self.terrain.num_rows - 1)
        curriculum = cfg.spawn == "curriculum"
        parts: dict[str, list] = {
            "friction": [],
            "mass": [],
            "level": [],
            "rng": [],
            "episode_length_rngs": [],
        }
        for s in seeds:
            rng = np.random.default_rng(s)
            parts["friction"].append(rng.uniform(*cfg.friction_range, size=block))
            parts["mass"].append(np.array([rng.uniform(*cfg.added_mass_range) for _ in range(block)]))
            parts["level"].append(
                rng.integers(0, top + 1, size=block) if curriculum else np.zeros(block, np.int64)
            )
            parts["rng"].append(rng.integers(1, 2**32 - 1, size=block, dtype=np.uint32))
            parts["episode_length_rngs"].append(np.random.default_rng(rng.integers(2**63)))
        draws = {k: (v if k == "episode_length_rngs" else np.concatenate(v)) for k, v in parts.items()}
        return block, draws

    def _block_index(self) -> np.ndarray:
        """(N,) each env's index within its block (the layout an env of the block's size gives it)."""
        return np.arange(self.num_envs) % self.block_size

    def _build_model(self, newton):
        explicit = self.cfg.actuator != "pd"  # explicit torques: MuJoCo's position actuators get no gains
        robot = anymal_builder(0.0 if explicit else self.cfg.kp, 0.0 if explicit else self.cfg.kd)
        keep = set(COLLISION_SETS[self.cfg.collision_shapes])
        collide = int(newton.ShapeFlags.COLLIDE_SHAPES)
        for s in range(len(robot.shape_flags)):
            if s not in keep:
                robot.shape_flags[s] &= ~collide
        self.shapes_per_robot, self.bodies_per_world = len(robot.shape_flags), len(robot.body_mass)
        scene = newton.ModelBuilder()
        newton.solvers.SolverMuJoCo.register_custom_attributes(scene)
        scene.replicate(robot, self.num_envs, spacing=(0.0, 0.0, 0.0))
        n, spr, bpw = self.num_envs, self.shapes_per_robot, self.bodies_per_world
        mu = self._foot_friction(self._draws["friction"])
        for w in range(n):  # per-world friction and base mass (legged_gym's domain randomisation)
            for s in range(w * spr, (w + 1) * spr):
                scene.shape_material_mu[s] = float(mu[w])
            b = w * bpw
            scene.body_mass[b] += float(self._draws["mass"][w])
            scene.body_inv_mass[b] = 1.0 / scene.body_mass[b]
        self.friction = mu.astype(np.float32)
        terrain_shape = len(scene.shape_flags)
        self.terrain.add_to_builder(scene)
        # MuJoCo takes the max of the two geoms' coefficients: with averaging the robot's shapes carry the
        # combined value and the terrain a coefficient below any of them (MuJoCo warns of NaNs at 0)
        average = self.cfg.friction_combine == "average"
        scene.shape_material_mu[terrain_shape] = 1e-3 if average else float(self.cfg.terrain_friction)
        if self.cfg.body_condim != 3:
            self._set_body_condim(scene, keep, terrain_shape)
        self._terrain_shape = terrain_shape
        if self.cfg.foot_contacts == "analytic":  # the feet's terrain contacts come from our kernel instead
            pairs = scene.shape_collision_filter_pairs
            pairs += [(w * spr + s, terrain_shape) for w in range(n) for s in FOOT_SHAPES]
        return scene.finalize(device=self.device)

    def _set_body_condim(self, scene, colliding: set[int], terrain_shape: int) -> None:
        """``body_condim`` on every colliding non-foot shape of every robot and on the terrain's shapes (the feet
        keep MuJoCo's default 3, which their contacts then take)."""
        condim = scene.custom_attributes["mujoco:condim"].values
        spr = self.shapes_per_robot
        body = sorted(colliding - set(FOOT_SHAPES))
        for w in range(self.num_envs):
            for s in body:
                condim[w * spr + s] = self.cfg.body_condim
        for s in range(terrain_shape, len(scene.shape_flags)):
            condim[s] = self.cfg.body_condim

    def _foot_friction(self, robot_mu: np.ndarray) -> np.ndarray:
        """Friction coefficient a foot of each env sees on the terrain, from the robot's drawn coefficients."""
        if self.cfg.friction_combine == "average":
            return 0.5 * (robot_mu + self.cfg.terrain_friction)
        return np.maximum(robot_mu, self.cfg.terrain_friction)

    def _make_solver(self, newton) -> None:
        from newton.sensors import SensorContact

        cfg, model = self.cfg, self.model
        self.solver = newton.solvers.SolverMuJoCo(
            model,
            use_mujoco_contacts=cfg.foot_contacts == "mujoco",
            solver="newton",
            iterations=cfg.solver_iterations,
            ls_iterations=cfg.ls_iterations,
            njmax=cfg.njmax,
            nconmax=cfg.nconmax,
            cone=cfg.cone,
            impratio=cfg.impratio,
        )
        groups = (BASE_SHAPES, THIGH_SHAPES, SHANK_SHAPES, FOOT_SHAPES)
        local = [s for g in groups for s in g]  # slot order of the contact table
        shapes = [w * self.shapes_per_robot + s for w in range(self.num_envs) for s in local]
        self.sensor = SensorContact(model, sensing_shapes=shapes, request_contact_attributes=False)
        order = {s: k for k, s in enumerate(shapes)}
        idx = np.array([order[s] for s in self.sensor.sensing_indices])  # sensor rows -> our (env, slot)
        self._sensor_env = wp.array((idx // len(local)).astype(np.int32))
        self._sensor_slot = wp.array((idx % len(local)).astype(np.int32))
        self.pipeline, contact_max = None, self.solver.get_max_contact_count()
        if cfg.foot_contacts == "analytic":
            # the pipeline for every shape but the feet (their pairs filtered in _build_model)
            self.pipeline = newton.CollisionPipeline(model, rigid_contact_max=contact_max, deterministic=True)
            self.contacts = self.pipeline.contacts()
        else:
            self.contacts = newton.Contacts(contact_max, 0, device=self.device)
        if cfg.foot_contacts != "mujoco":
            spr = self.shapes_per_robot
            feet = [w * spr + s for w in range(self.num_envs) for s in FOOT_SHAPES]
            self._foot_shapes = wp.array(feet, dtype=int, device=self.device)
        if cfg.foot_contacts == "feet_only":  # the body shapes' table slots, checked against the field
            kept = set(COLLISION_SETS[cfg.collision_shapes])
            slots = [s if s in kept else -1 for s in local[: K.C_FOOT]]
            checked = [[w * spr + s if s >= 0 else -1 for s in slots] for w in range(self.num_envs)]
            self._checked_shapes = wp.array(np.array(checked, np.int32), dtype=int, device=self.device)
        import mujoco_warp as mjw

        iters = int(mjw.OverflowType.ITERATIONS) | int(mjw.OverflowType.LS_ITERATIONS)
        # capacity overflows (dropped contacts / constraint rows) are counted; solver iteration limits are not
        self._capacity_bits = (
            int(mjw.OverflowType.ALL)
            & ~iters
            & ~int(mjw.OverflowType.CCD)
            & ~int(mjw.OverflowType.EPA_HORIZON)
        ) | int(self.solver.OverflowBits.SOLVER_NCONMAX)
        opt = self.solver.mjw_model.opt
        if hasattr(opt, "warn_overflow"):
            opt.warn_overflow = int(opt.warn_overflow) & ~iters
        kinds = set(self.sensor.solver_observable_kinds) | {
            newton.solvers.SolverMuJoCo.ObservableKind.OVERFLOW
        }
        self.observables = self.solver.observables(kinds=kinds, contacts=self.contacts)

    def _allocate(self) -> None:
        n, model = self.num_envs, self.model
        self.state_0, self.state_1, self.control = model.state(), model.state(), model.control()
        self.scanner = HeightScanner(self.terrain, self.device)
        self.task = self._make_task()
        self.net = actuator_net(self.device)
        self._torques = wp.zeros((n, K.NUM_JOINTS), dtype=wp.float32)
        self._actuator_state = wp.zeros((n, K.NUM_JOINTS, ACTUATOR_STATE_SIZE), dtype=wp.float32)
        self.curriculum = self._make_curriculum()
        self._origins = wp.array(self._spawn_origins(), dtype=wp.vec3)
        self._rows = wp.zeros((n, K.TASK_DIM), dtype=wp.float32)
        self._allocate_outputs(self._draws["rng"], wp.zeros((n, K.NUM_JOINTS), dtype=wp.float32))
        self._contact_f = wp.zeros((n, K.NUM_CONTACT_SLOTS), dtype=wp.float32)
        self._terms = wp.zeros((n, K.NUM_TERMS), dtype=wp.float32)
        self._world_mask = wp.zeros(n + 1, dtype=wp.bool)
        self._overflow = wp.zeros(n, dtype=wp.int32)  # per world: overflowed substeps since construction
        self._common_step = wp.zeros(1, dtype=wp.int32)  # steps since construction (legged_gym's push clock)
        self._diverged = wp.zeros((n, len(K.DIVERGED_CAUSES)), dtype=wp.int32)
        self._off_field = wp.zeros(n, dtype=wp.int32)
        self._step_outputs = self._make_step_outputs()
        self.reward_terms, self.contact_forces = wp.to_torch(self._terms), wp.to_torch(self._contact_f)
        self.task_rows = wp.to_torch(self._rows)
        self.torques, self.actuator_state = wp.to_torch(self._torques), wp.to_torch(self._actuator_state)
        self.terrain_level = wp.to_torch(self.curriculum.level)
        self.diverged_count = wp.to_torch(self._diverged)
        self.off_field_count = wp.to_torch(self._off_field)
        self.overflow_count = wp.to_torch(self._overflow)
        self._logged_counts = np.zeros((n, 2 + len(K.DIVERGED_CAUSES)), dtype=np.int64)
        """[env, (overflows, off-field ends, diverged by cause)]: the counters as ``log_metrics`` last reported."""

    def _make_step_outputs(self) -> K.StepOutputs:
        """The post-step kernel's output arrays in one struct (the same arrays the torch views show)."""
        out = K.StepOutputs()
        out.terms, out.reward, out.done, out.time_out = self._terms, self._reward, self._done, self._time_out
        out.outcome, out.episode_steps, out.reset_world_mask = (
            self._outcome,
            self._episode_steps,
            self._world_mask,
        )
        out.diverged, out.off_field = self._diverged, self._off_field
        return out

    def _make_task(self) -> K.LocoTask:
        cfg, t = self.cfg, K.LocoTask()
        dt = self.policy_dt
        t.dt, t.max_steps, t.bodies_per_world = dt, self.max_episode_length, self.bodies_per_world
        t.resample_steps = max(1, int(round(cfg.resampling_time_s / dt)))
        t.kp, t.kd, t.effort_limit = cfg.kp, cfg.kd, cfg.effort_limit
        t.actuator = ACTUATORS[cfg.actuator]
        t.saturation_effort, t.velocity_limit = cfg.saturation_effort, cfg.velocity_limit
        t.net_torque_speed = int(cfg.actuator_net_torque_speed)
        t.action_scale, t.action_clip = cfg.action_scale, cfg.clip_actions
        t.default_q = wp.array(np.array(DEFAULT_JOINT_ANGLES, dtype=np.float32))
        scales = [getattr(cfg.rewards, name) * dt for name in K.REWARD_TERMS]
        t.scales = wp.array(np.array(scales, dtype=np.float32))
        t.tracking_sigma, t.only_positive = cfg.tracking_sigma, int(cfg.only_positive_rewards)
        t.cmd_vx, t.cmd_vy, t.cmd_yaw = cfg.command_vx, cfg.command_vy, cfg.command_yaw
        t.heading_mode, t.min_cmd_norm = int(cfg.heading_command), cfg.min_command_norm
        o, z, r = cfg.obs_scales, cfg.noise, cfg.reset
        t.obs_lin_vel, t.obs_ang_vel, t.obs_dof_vel = o.lin_vel, o.ang_vel, o.dof_vel
        t.obs_height, t.obs_clip = o.height_measurements, o.clip
        t.noise_level = cfg.noise_level
        t.noise_dof_pos, t.noise_dof_vel, t.noise_lin_vel = z.dof_pos, z.dof_vel, z.lin_vel
        t.noise_ang_vel, t.noise_gravity, t.noise_height = z.ang_vel, z.gravity, z.height_measurements
        (t.reset_dof_lo, t.reset_dof_hi), t.reset_xy = r.joint_scale, r.xy
        t.reset_vel, t.base_height = r.base_velocity, r.base_height
        t.base_contact_force, t.collision_force = cfg.base_contact_force, cfg.collision_force
        t.foot_contact_force, t.air_time_target = cfg.foot_contact_force, cfg.air_time_target
        t.max_joint_speed, t.max_base_speed = cfg.max_joint_speed, cfg.max_base_speed
        return t

    def _make_curriculum(self) -> K.Curriculum:
        """legged_gym's terrain curriculum state: fixed column per env (types in equal shares), start levels
        U{0..curriculum_max_init_level}; disabled (and unused) unless spawn is 'curriculum'."""
        ter, cur = self.terrain, K.Curriculum()
        cols = ter.num_cols
        cur.enabled = int(self.cfg.spawn == "curriculum")
        cur.tile_origins = wp.array(ter.tile_centers(), dtype=wp.vec3)
        cur.column = wp.array((self._block_index() * cols // self.block_size).astype(np.int32))
        cur.level = wp.array(self._draws["level"].astype(np.int32))
        cur.up_distance = ter.cfg.tile_size / 2
        cur.episode_s = self.cfg.episode_length_s
        return cur

    def _spawn_origins(self) -> np.ndarray:
        """(N, 3) env origins [m] of the nominal start (see ``QuadrupedEnvConfig.spawn``)."""
        ter, n = self.terrain, self.num_envs
        rows, cols = ter.num_rows, ter.num_cols
        if self.cfg.spawn == "middle":
            x, y = ter.tiles_middle()
            return np.tile(np.array([x, y, 0.0], np.float32), (n, 1))
        if self.cfg.spawn == "curriculum":
            centers = ter.tile_centers()
            return centers[self.curriculum.level.numpy(), self.curriculum.column.numpy()]
        if self.cfg.spawn == "tiles":
            tiles = np.tile(
                np.random.default_rng(ter.cfg.seed).integers(0, rows * cols, size=self.block_size),
                n // self.block_size,
            )
            return np.stack([ter.tile_center(t // cols, t % cols) for t in tiles]).astype(np.float32)
        return np.stack([ter.tile_center(r, c) for r, c in zip(*self.tile_of_env(), strict=True)]).astype(
            np.float32
        )

    def tile_of_env(self) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of each env's spawn tile (validation layout)."""
        cols = self.terrain.num_cols
        t = self._block_index() % self.terrain.num_tiles
        return t // cols, t % cols

    # --- physics ------------------------------------------------------------------------------------------------
    def _simulate(self) -> None:
        """``decimation`` x (drive torques from the targets in ``control``, solver substep), then the
        contact-force table."""
        for _ in range(self.cfg.decimation):
            # the drive and its targets; the state before the substep and the actuator net's memory (advanced in
            # place); then where the torques go: Newton's joint_f (explicit actuators) and the torque penalty's table
            drive = [self.task, self.net, self.control.joint_target_q]
            state = [self.state_0.joint_q, self.state_0.joint_qd, self._actuator_state]
            torques = [self.control.joint_f, self._torques]
            self._launch(K.drive_kernel, (self.num_envs, K.NUM_JOINTS), drive + state + torques)
            if self.cfg.foot_contacts != "mujoco":
                self._collide_analytic()
            self.solver.step(
                self.state_0,
                self.state_1,
                self.control,
                self.contacts,
                self.cfg.sim_dt,
                observables=self.observables,
            )
            self.state_0, self.state_1 = self.state_1, self.state_0
            self._launch(
                K.count_overflow_kernel,
                self.num_envs,
                [self.observables.overflow, self._capacity_bits, self._overflow],
            )
        self.sensor.update(self.state_0, self.contacts, observables=self.observables)
        self._launch(
            K.contact_table_kernel,
            len(self.sensor.sensing_indices),
            [self.sensor.total_force, self._sensor_env, self._sensor_slot, self._contact_f],
        )
        if self.cfg.foot_contacts == "feet_only":
            self._touch_body_shapes()

    def _touch_body_shapes(self) -> None:
        """``feet_only``: the body shapes that reach into the terrain marked in the contact table."""
        import newton

        from sim.quadruped import foot_contacts as FC

        m = self.model
        shapes = [m.shape_body, m.shape_transform, m.shape_scale, m.shape_type, int(newton.GeoType.BOX)]
        inputs = [self.scanner.field, self.state_0.body_q, *shapes, self._checked_shapes, self._contact_f]
        self._launch(FC.body_terrain_kernel, self._checked_shapes.shape, inputs)

    def _collide_analytic(self) -> None:
        """``foot_contacts`` analytic: Newton's pipeline collides every shape but the feet into ``contacts``
        (feet_only: an empty buffer), then one thread per foot appends its closed-form terrain contact
        (``sim.quadruped.foot_contacts``)."""
        from sim.quadruped import foot_contacts as FC

        m, c = self.model, self.contacts
        if self.pipeline is not None:
            self.pipeline.collide(self.state_0, c)
        else:
            self._launch(FC.foot_contacts_begin_kernel, 1, [c.rigid_contact_count, c.contact_generation])
        shapes = [m.shape_body, m.shape_transform, m.shape_scale, m.shape_margin, self._foot_shapes]
        limits = [self._terrain_shape, c.rigid_contact_max, c.rigid_contact_count]
        slots = [
            c.rigid_contact_shape0,
            c.rigid_contact_shape1,
            c.rigid_contact_point0,
            c.rigid_contact_point1,
        ]
        surface = [c.rigid_contact_offset0, c.rigid_contact_offset1, c.rigid_contact_margin0]
        written = slots + surface + [c.rigid_contact_margin1, c.rigid_contact_normal]
        inputs = [self.scanner.field, self.state_0.body_q, *shapes, *limits, *written]
        self._launch(FC.foot_contacts_kernel, self._foot_shapes.shape[0], inputs)
        count = [c.rigid_contact_count, self._foot_shapes.shape[0], c.rigid_contact_max]
        self._launch(FC.foot_contacts_count_kernel, 1, count)

    def physics_step(self) -> None:
        """One policy step of physics with the joint targets already in ``control`` (``_simulate``), replayed
        from a CUDA graph on GPU (decimation is even, so the state buffers swap back to where they were
        captured). Public for the benchmarks, which time the physics alone."""
        if not self.is_cuda or self.cfg.decimation % 2:
            self._simulate()
            return
        if self._wp_device.is_capturing:  # in a caller's graph (learn.captured_rollout): record the substeps
            self._simulate()  # (a failed capture puts the swapped state buffers back itself)
            return
        if self._graph is None:
            self._simulate()  # compile every kernel outside the capture
            try:
                with wp.ScopedCapture(device=self._wp_device) as cap:
                    self._simulate()
                self._graph = cap.graph
            except Exception as e:
                print(
                    f"note: CUDA graph capture of the physics failed ({e}); stepping without a graph",
                    flush=True,
                )
                self._graph = False
            return
        if self._graph is False:
            self._simulate()
        else:
            wp.capture_launch(self._graph)

    @contextlib.contextmanager
    def graph_recording(self):
        """MuJoCo Warp's solver loop unrolled to its ``solver_iterations`` while a caller records steps into its
        own graph: the loop's conditional node ends and restarts the stream capture, and torch's allocator
        recognises its graph's allocations by the capture's id (converged worlds skip the extra iterations)."""
        opt = self.solver.mjw_model.opt
        conditional = opt.graph_conditional
        opt.graph_conditional = False
        try:
            yield
        finally:
            opt.graph_conditional = conditional

    def _refresh(self, mask: wp.array, world_mask: wp.array, observe: wp.array) -> None:
        """After joint states of masked envs were written: clear their MuJoCo warm start and applied forces (the
        state itself is kept: flags=0) and their actuator net's recurrent state, forward kinematics, then
        observations of the envs in ``observe``."""
        import newton

        s = self.state_0
        self.solver.reset(s, world_mask=world_mask, flags=0)
        self._launch(
            K.zero_actuator_state_kernel, (self.num_envs, K.NUM_JOINTS), [mask, self._actuator_state]
        )
        newton.eval_fk(self.model, s.joint_q, s.joint_qd, s, mask=mask)
        self._observe(observe)

    def _observe(self, mask: wp.array) -> None:
        s = self.state_0
        # the task and the height scan; the envs to observe, their bodies, joints, task rows and noise RNG; then
        # the observations it writes
        scan = [self.scanner.field, self.scanner.offsets]
        state = [s.body_q, s.body_qd, s.joint_q, s.joint_qd, self._rows, self._rng]
        self._launch(K.observe_kernel, self.num_envs, [self.task, *scan, mask, *state, self._obs])

    # --- VecEnv protocol ----------------------------------------------------------------------------------------
    def reset(self) -> torch.Tensor:
        s = self.state_0
        # the task, terrain and env origins, the mask (every env); then the state and RNG the draw writes
        draw = [self.task, self.scanner.field, self._origins, self._all]
        self._launch(K.reset_kernel, self.num_envs, [*draw, s.joint_q, s.joint_qd, self._rows, self._rng])
        if self.cfg.random_initial_episode_length:
            steps = np.concatenate(
                [
                    g.integers(0, self.max_episode_length, size=self.block_size)
                    for g in self._draws["episode_length_rngs"]
                ]
            )
            self.task_rows[:, K.T_STEPS] = torch.as_tensor(steps, dtype=torch.float32, device=self.device)
        self.contact_forces.zero_()
        self._world_mask.fill_(True)
        self._refresh(self._all, self._world_mask, self._all)
        return self._clear_outputs()

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        self.actions.copy_(actions)
        n = self.num_envs
        self._launch(
            K.apply_actions_kernel, (n, K.NUM_JOINTS), [self.task, self._actions, self.control.joint_target_q]
        )
        self.physics_step()
        self._post_step()
        self._launch(K.advance_step_kernel, 1, [self._common_step])
        if self._push_every:
            # push speed, interval and the step counter; the envs it skips (just reset); the joint_qd and RNG it writes
            push = [self.cfg.max_push_vel, self._push_every, self._common_step]
            self._launch(K.push_kernel, n, [*push, self._done, self.state_0.joint_qd, self._rng])
        self._refresh(self._done, self._world_mask, self._all)  # the ended envs were just reset
        return self._step_result()

    def _post_step(self) -> None:
        """Commands, rewards, termination and resets from the current physics state and contact table."""
        s = self.state_0
        # the task, terrain, curriculum and env origins; the step's physics (state, torques, actions, contacts);
        # then the task rows and RNG it advances and the outputs it writes (ended envs' joint states are reset)
        setup = [self.task, self.scanner.field, self.curriculum, self._origins]
        physics = [s.body_q, s.body_qd, s.joint_q, s.joint_qd, self._torques, self._actions, self._contact_f]
        written = [self._rows, self._rng, self._step_outputs]
        self._launch(K.post_step_kernel, self.num_envs, setup + physics + written)

    def capture(self, env_ids: torch.Tensor | None = None) -> torch.Tensor:
        return self._gather(self._capture_ids(env_ids))

    def _gather(self, ids: torch.Tensor) -> torch.Tensor:
        out = torch.empty((ids.shape[0], self.state_dim), dtype=torch.float32, device=self.device)
        s = self.state_0
        self._launch(
            K.gather_state_kernel,
            tuple(out.shape),
            [wp.from_torch(ids), s.joint_q, s.joint_qd, self._rows, wp.from_torch(out)],
        )
        return out

    def restore(self, states: torch.Tensor, mask: torch.Tensor, new_episode: bool = False) -> None:
        src, m = restore_inputs(states, mask, self)
        s = self.state_0
        self._launch(
            K.scatter_state_kernel,
            (self.num_envs, self.state_dim),
            [src, m, int(new_episode), s.joint_q, s.joint_qd, self._rows],
        )
        if new_episode and not self.cfg.restore_keeps_command:
            self._launch(K.restart_command_kernel, self.num_envs, [self.task, m, self._rows, self._rng])
        self._launch(K.world_mask_kernel, self.num_envs, [m, self._world_mask])
        self._refresh(m, self._world_mask, m)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Joint and task state, observation, RNGs, the push counter and the curriculum's per-env level and origin
        (a resumed curriculum run goes on from the levels it reached; MuJoCo's warm start is not saved)."""
        return {
            "rows": self.capture(),
            "obs": self.obs.clone(),
            "rng": self.rng_state(),
            "common_step": torch.tensor(self.common_step),
            "terrain_level": self.terrain_level.clone(),
            "origins": wp.to_torch(self._origins).clone(),
        }

    def load_state_dict(self, d: dict[str, torch.Tensor]) -> None:
        if "terrain_level" in d:  # checkpoints written before 2026-12-14 lack the curriculum
            self.terrain_level.copy_(d["terrain_level"].to(self.device))
            wp.to_torch(self._origins).copy_(d["origins"].to(self.device))
        self.restore(
            d["rows"].to(self.device), torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        )
        self.obs.copy_(d["obs"].to(self.device))  # the saved (noisy) observation, not a fresh draw
        self.load_rng_state(d["rng"])
        self._common_step.fill_(int(d["common_step"]))

    @property
    def common_step(self) -> int:
        """Env steps since construction (or since the loaded checkpoint's); reads the device."""
        return int(self._common_step.numpy()[0])

    # --- task metrics and geometry -------------------------------------------------------------------------------
    def planar_command(self, envs: slice = slice(None)) -> torch.Tensor:
        """(n, 2) view of the envs' commanded planar base velocity [m/s] (x forward, y left, in the base
        frame, as legged_gym commands it): what ``env/command_speed`` and the probe measure."""
        return self.task_rows[envs, K.T_CMD : K.T_CMD + 2]

    def log_metrics(self, envs: slice = slice(None)) -> dict[str, float]:
        """Per-iteration figures of the envs ``envs`` (all, or a pack's run's block: ``sim.env_slice``) for the
        run's log: ``env/contact_overflows`` (world-substeps whose contacts or constraint rows overflowed their
        capacity since these envs' last report), ``env/off_field`` (episodes ended since then because the base
        walked off the terrain, ``K.OUTCOME_OFF_FIELD``: truncated like a time-out), ``env/diverged_<cause>``
        (envs reset as diverged since then, by the first check they failed: ``nonfinite`` values, ``base_speed``,
        ``joint_speed``), ``env/command_speed`` (the mean planar speed [m/s] of these envs' current velocity
        commands: what the ISB's restarts shift when they keep stored commands, ``restore_keeps_command``) and,
        with the curriculum, ``env/terrain_level`` (mean level of these envs). One device->host copy."""
        counts = torch.cat(
            [self.overflow_count[envs, None], self.off_field_count[envs, None], self.diverged_count[envs]],
            dim=1,
        ).double()
        speed = self.planar_command(envs).double().norm(dim=1).mean().reshape(1)
        parts = [counts.flatten(), speed]
        if self.curriculum.enabled:
            parts.append(self.terrain_level[envs].double().sum().reshape(1))
        host = torch.cat(parts).cpu().numpy()
        counts = host[: counts.numel()].reshape(counts.shape).astype(np.int64)
        new = (counts - self._logged_counts[envs]).sum(axis=0)
        self._logged_counts[envs] = counts
        out = {"env/contact_overflows": float(new[0]), "env/off_field": float(new[1])}
        for name, n in zip(K.DIVERGED_CAUSES, new[2:], strict=True):
            out[f"env/diverged_{name}"] = float(n)
        out["env/command_speed"] = float(host[counts.size])
        if self.curriculum.enabled:
            out["env/terrain_level"] = float(host[-1]) / counts.shape[0]  # per env of the block
        return out

    def episode_metrics(self, outcome: torch.Tensor, steps: torch.Tensor) -> dict[str, torch.Tensor]:
        """success: the episode ran to its time limit without a base contact."""
        return {"success": outcome == K.OUTCOME_TIMEOUT, "nonfinite": outcome == K.OUTCOME_NONFINITE}

    def eval_groups(self) -> dict[str, torch.Tensor]:
        """Env masks of the validation report (spawn='validation'): Easy = tiles of difficulty < 0.5, Hard = the
        rest (legged_gym's difficulty; in the column layouts d = row / num_rows), and one mask per terrain type
        over every tile of that type (a layout may give a type several columns, or scatter it)."""
        rows, cols = self.tile_of_env()
        ter = self.terrain
        d = torch.as_tensor(ter.tile_difficulty[rows, cols], device=self.device)
        groups = {"easy": d < 0.5, "hard": d >= 0.5}
        kind = ter.tile_types[rows, cols]
        for t, name in enumerate(ter.type_names):
            groups[name] = torch.as_tensor(kind == t, device=self.device)
        return groups

    def positions(self, states: torch.Tensor) -> torch.Tensor:
        """Base positions [m] of captured states (M, state_dim) -> (M, 3)."""
        return states[:, K.S_Q : K.S_Q + 3]

    # --- recordings (sim.protocol.Bodies) --------------------------------------------------------------------------
    def _world0_shapes(self) -> np.ndarray:
        """Shape indices of the first robot (every shape of world 0; the terrain belongs to none)."""
        return np.flatnonzero(self.model.shape_world.numpy() == 0)

    def body_geometry(self) -> dict:
        """The robot's collision primitives per body (``sim.protocol.Bodies``): the boxes, spheres (feet) and
        cylinders of the URDF's collision model, hips included."""
        import newton

        m, shapes = self.model, self._world0_shapes()
        kinds = {
            int(newton.GeoType.BOX): "box",
            int(newton.GeoType.SPHERE): "sphere",
            int(newton.GeoType.CYLINDER): "cylinder",
            int(newton.GeoType.CAPSULE): "cylinder",
        }
        types, body = m.shape_type.numpy()[shapes], m.shape_body.numpy()[shapes]
        scale, xform = m.shape_scale.numpy()[shapes], m.shape_transform.numpy()[shapes]
        out: dict = {}
        for code, kind in kinds.items():
            sel = types == code
            if sel.any():
                part = {
                    "body": body[sel],
                    "size": scale[sel],
                    "position": xform[sel, :3],
                    "quaternion": xform[sel, 3:],
                }
                out[kind] = (
                    {k: np.concatenate([out[kind][k], v]) for k, v in part.items()} if kind in out else part
                )
        names = [label.split("/")[-1] for label in m.body_label[: self._bodies_per_world()]]
        return {"names": names, "shapes": out}

    def _bodies_per_world(self) -> int:
        return self.model.body_count // self.num_envs

    def body_poses(self) -> torch.Tensor:
        """(N, 13, 7) world poses of base, hips, thighs and shanks (Newton's body_q: position, quaternion xyzw)."""
        return wp.to_torch(self.state_0.body_q).view(self.num_envs, self._bodies_per_world(), 7)

    def state_body_poses(self, states: torch.Tensor) -> torch.Tensor:
        """(M, 13, 7) the body poses of captured states (M, state_dim), by Newton's forward kinematics of their joint
        coordinates on a scratch state, ``num_envs`` states at a time (the envs' own state is not touched)."""
        import newton

        n, b = self.num_envs, self._bodies_per_world()
        if not hasattr(self, "_fk"):  # scratch joint coordinates and state, once
            self._fk = (
                wp.clone(self.state_0.joint_q),
                wp.zeros_like(self.state_0.joint_qd),
                self.model.state(),
            )
        q, qd, scratch = self._fk
        out = []
        for chunk in states.split(n):
            rows = wp.to_torch(q).view(n, K.COORDS)
            rows[: chunk.shape[0]] = chunk[:, K.S_Q : K.S_Q + K.COORDS].to(rows.dtype)
            newton.eval_fk(self.model, q, qd, scratch)
            out.append(wp.to_torch(scratch.body_q).view(n, b, 7)[: chunk.shape[0]].clone())
        return torch.cat(out) if out else torch.zeros(0, b, 7, device=self.device)

    def body_markers(self) -> dict:
        """The feet (points, active where the contact table holds more than ``foot_contact_force``) and the velocity
        command as an arrow from the base (vx, vy in the base's yaw frame, as legged_gym commands them)."""
        poses = self.body_poses()
        if not hasattr(self, "_feet"):  # the feet's bodies and offsets in them, once
            feet = list(FOOT_SHAPES)
            self._feet = (
                torch.as_tensor(self.model.shape_body.numpy()[feet], device=self.device).long(),
                torch.as_tensor(self.model.shape_transform.numpy()[feet, :3], device=self.device),
            )
        body, offset = self._feet
        pose = poses[:, body]  # (N, 4, 7)
        feet_at = pose[..., :3] + quat_rotate(pose[..., 3:], offset.expand_as(pose[..., :3]))
        touching = (
            self.contact_forces[:, K.C_FOOT : K.C_FOOT + len(FOOT_SHAPES)] > self.cfg.foot_contact_force
        )
        base = poses[:, 0]
        yaw = quat_yaw(base[:, 3:])
        vx, vy = self.task_rows[:, K.T_CMD], self.task_rows[:, K.T_CMD + 1]
        command = torch.stack(
            [
                vx * torch.cos(yaw) - vy * torch.sin(yaw),
                vx * torch.sin(yaw) + vy * torch.cos(yaw),
                torch.zeros_like(vx),
            ],
            dim=1,
        )
        return {
            "points": {"feet": (feet_at, touching)},
            "arrows": {"command": (base[:, None, :3], command[:, None])},
        }

    def nominal_origins(self) -> torch.Tensor:
        """(N, 3) each env's nominal start [m]: the middle of the terrain, a tile centre, or (curriculum) its
        current level's tile centre."""
        return wp.to_torch(self._origins)

    @property
    def state_group_names(self) -> tuple[str, ...]:
        """The groups of ``state_groups``: the terrain types (``Terrain.type_names``), then "border" (off the
        tiles)."""
        return (*self.terrain.type_names, "border")

    def state_groups(self, states: torch.Tensor) -> torch.Tensor:
        """The terrain type under each captured state's base (M,), an index into ``state_group_names``: where the
        ISB's picks stand against V's states (``buffer.isb``)."""
        return self.terrain.type_under(self.positions(states)[:, :2])

    def scene(self) -> dict:
        """Static geometry for visualisation: the terrain as a triangle mesh coloured by height."""
        return {"mesh": self.terrain.mesh()}
