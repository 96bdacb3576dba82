"""The planner's settings, by part: :class:`PlannerConfig` is composed of six sections, each a
frozen dataclass with its own validation and a one-line doc per field.

* :class:`SamplingConfig` -- the MPPI iteration: trajectory shape, samples, temperature, the
  anytime options (:mod:`torch_mppi.mppi`).
* :class:`CostConfig` -- the cost terms' weights and the goal metric (:mod:`torch_mppi.costs`).
* :class:`LimitsConfig` -- the flatness limits (:class:`~torch_mppi.costs.FlatnessConstraints`).
* :class:`SafetyConfig` -- the vehicle sphere, margins, the exact check and its rules, and the
  clearance the cost reads (:mod:`torch_mppi.safety`, :mod:`torch_mppi.clearance`).
* :class:`WarmStartConfig` -- the warm-start candidates (:mod:`torch_mppi.warm_start`).
* :class:`RecoveryConfig` -- the recovery ladder (:mod:`torch_mppi.recovery`).

Flat access keeps working: ``PlannerConfig(N=250, w_risk=20)``, ``config.N``,
``dataclasses.replace(config, w_risk=0)`` and the presets take and give the flat field names;
``config.sampling`` is the section. Values the paper leaves open were chosen by measurement
(``docs/results/README.md``, "How the parameters were chosen").
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from . import validate
from .clearance import CLEARANCE_MODES
from .costs import GOAL_METRICS
from .fields import FieldOptions
from .safety import MAX_CHECK_DT

__all__ = [
    "PlannerConfig",
    "SamplingConfig",
    "CostConfig",
    "LimitsConfig",
    "SafetyConfig",
    "WarmStartConfig",
    "RecoveryConfig",
    "SECTIONS",
    "THRUST_AUTHORITY",
    "Composed",
]

#: share of the vehicle's full thrust the planner may use (:meth:`PlannerConfig.for_vehicle`):
#: the controller keeps 20 % authority to correct tracking errors
THRUST_AUTHORITY = 0.8


def _put(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


def _lengths(obj, f: str) -> None:
    v = getattr(obj, f)
    name = f"PlannerConfig.{f}"
    if isinstance(v, (str, bytes)) or not hasattr(v, "__len__"):
        validate.fail(name, "a sequence of positive lengths [m]", v)
    _put(obj, f, tuple(validate.number(x, f"{name}[{i}]", positive=True) for i, x in enumerate(v)))


@dataclass(frozen=True)
class SamplingConfig:
    """The MPPI iteration (paper Sec. IV-C) and its anytime options (issue #22)."""

    #: waypoints per trajectory (segments)
    P: int = 2
    #: duration of each segment [s]; the horizon is ``P * T``
    T: float = 2.5
    #: samples per MPPI iteration
    N: int = 50
    #: MPPI iterations per plan (the cap of the anytime loop)
    n_iter: int = 200
    #: standard deviation [m] of the waypoint perturbation per axis (a zero axis is never perturbed)
    sigma: tuple[float, float, float] = (0.15, 0.15, 0.0)
    #: ``lambda`` of the weights ``exp(-(S_i - min S) / lambda)``, in cost units
    temperature: float = 0.02
    #: cost sample times over the horizon, both ends included: ``dt = P T / (K - 1)``
    K: int = 51
    #: anytime convergence: stop once the best cost improved by less than this (relative); None: off
    tol: float | None = None
    #: the iterations ``tol`` looks back over
    converge_window: int = 5
    #: with ``tol``: the largest max/min ratio of the effective sample sizes over the window
    ess_ratio: float = 2.0
    #: rate of the adaptive sampling spread (:class:`torch_mppi.mppi.Adapt`); 0: the fixed ``sigma``
    sigma_adapt: float = 0.0
    #: the adaptive spread's lower bound, a multiple of ``sigma``
    sigma_floor: float = 0.2
    #: the adaptive spread's upper bound, a multiple of ``sigma``
    sigma_ceiling: float = 2.0
    #: lowest-cost samples carried into the next iteration's update (0: off)
    elites: int = 0
    #: with ``sigma_adapt``: the spread a plan starts from, a multiple of ``sigma``
    sigma_start: float = 1.0
    #: the last iteration's cheapest samples checked when the mean and the best sample fail (0: off)
    fallback_samples: int = 0

    def __post_init__(self):
        name = lambda f: f"PlannerConfig.{f}"  # noqa: E731
        for f, lo in (("P", 1), ("N", 2), ("n_iter", 1), ("K", 2)):
            _put(self, f, validate.integer(getattr(self, f), name(f), min=lo))
        # upper bounds keep every input where float32 arithmetic stays meaningful
        _put(self, "T", validate.number(self.T, name("T"), positive=True, max=1e4))
        _put(self, "temperature", validate.number(self.temperature, name("temperature"), min=1e-8, max=1e8))
        sigma = validate.vec3(self.sigma, name("sigma"), nonneg=True, max=100.0)
        if not any(sigma):
            validate.fail(name("sigma"), "3 standard deviations >= 0, not all zero", self.sigma)
        _put(self, "sigma", sigma)
        if self.tol is not None:
            _put(self, "tol", validate.number(self.tol, name("tol"), nonneg=True, max=1.0))
        _put(self, "converge_window", validate.integer(self.converge_window, name("converge_window"), min=1))
        _put(self, "ess_ratio", validate.number(self.ess_ratio, name("ess_ratio"), min=1.0, max=1e9))
        _put(self, "sigma_adapt", validate.number(self.sigma_adapt, name("sigma_adapt"), nonneg=True, max=1.0))
        _put(self, "sigma_floor", validate.number(self.sigma_floor, name("sigma_floor"), positive=True, max=1.0))
        _put(self, "sigma_ceiling", validate.number(self.sigma_ceiling, name("sigma_ceiling"), min=1.0, max=100.0))
        _put(self, "elites", validate.integer(self.elites, name("elites"), min=0, max=self.N))
        _put(self, "sigma_start", validate.number(self.sigma_start, name("sigma_start"), positive=True, max=100.0))
        _put(
            self,
            "fallback_samples",
            validate.integer(self.fallback_samples, name("fallback_samples"), min=0, max=self.N),
        )

    @property
    def horizon(self) -> float:
        return self.P * self.T


@dataclass(frozen=True)
class CostConfig:
    """The cost terms' weights (paper Eq. 10-14, and our terms) and the goal metric."""

    #: terminal goal distance (Eq. 11)
    w_goal: float = 1.0
    #: running goal distance (our progress term)
    w_progress: float = 0.3
    #: the obstacle indicator (Eq. 13)
    w_obstacle: float = 1000.0
    #: the risk term ``rho`` (Eq. 14); :meth:`PlannerConfig.paper` keeps the paper's 5
    w_risk: float = 20.0
    #: the flatness constraints (speed, thrust, tilt, body rate; Eq. 12)
    w_constraint: float = 100.0
    #: the graded penetration depth next to the indicator (0: off)
    w_penetration: float = 1000.0
    #: the bound-clearance rule as a soft constraint (issue #27)
    w_bound: float = 1000.0
    #: ``"geodesic"`` (the world's cost-to-go) or ``"euclidean"`` (the paper) goal distance
    goal_metric: str = "geodesic"
    #: grid spacing [m] of the cost-to-go
    geodesic_resolution: float = FieldOptions.resolution
    #: extra inflation [m] of the cost-to-go's obstacles (beyond the vehicle radius)
    geodesic_margin: float = FieldOptions.margin

    def __post_init__(self):
        name = lambda f: f"PlannerConfig.{f}"  # noqa: E731
        for f in ("w_goal", "w_progress", "w_obstacle", "w_risk", "w_constraint"):
            _put(self, f, validate.number(getattr(self, f), name(f), nonneg=True, max=1e9))
        _put(self, "goal_metric", validate.one_of(self.goal_metric, name("goal_metric"), GOAL_METRICS))
        _put(
            self,
            "geodesic_resolution",
            validate.number(self.geodesic_resolution, name("geodesic_resolution"), positive=True),
        )
        for f in ("geodesic_margin", "w_penetration"):
            _put(self, f, validate.number(getattr(self, f), name(f), nonneg=True))
        _put(self, "w_bound", validate.number(self.w_bound, name("w_bound"), nonneg=True, max=1e9))


@dataclass(frozen=True)
class LimitsConfig:
    """The flatness limits of a Crazyflie 2 (:meth:`PlannerConfig.for_vehicle` sets the thrust)."""

    #: speed limit [m/s]
    v_max: float = 3.0
    #: mass-normalised thrust limit [m/s^2] (0.8 of the vehicle's full thrust)
    thrust_max: float = 17.5
    #: thrust direction within this angle of vertical [rad]
    tilt_max: float = 0.75
    #: roll/pitch rate limit [rad/s]
    body_rate_max: float = 6.0

    def __post_init__(self):
        for f in ("v_max", "thrust_max", "tilt_max", "body_rate_max"):
            _put(self, f, validate.number(getattr(self, f), f"PlannerConfig.{f}", positive=True, max=1e4))


@dataclass(frozen=True)
class SafetyConfig:
    """The vehicle's sphere, the exact check and its rules, and the clearance the cost reads."""

    #: the collision sphere [m] (:meth:`PlannerConfig.for_vehicle` takes it from the vehicle)
    vehicle_radius: float = 0.06
    #: extra inflation [m] of obstacles in the obstacle terms (the ``inflate`` baseline's margin)
    obstacle_margin: float = 0.0
    #: time step [s] of the exact python-fcl check
    check_dt: float = 0.01
    #: the stop must keep the hover clearance; None: on for planners with a risk term
    stop_clearance: bool | None = None
    #: the plan must keep its own bound from obstacles; None: on for planners with a risk term
    bound_clearance: bool | None = None
    #: the stop's duration [s] at the end of the horizon that is checked
    stop_window: float = 0.5
    #: ``"interval"`` (a lower bound between sample times) or ``"samples"`` (the paper: at them only)
    clearance: str = "interval"
    #: the interval bound's refinement step [s]
    clearance_dt: float = 0.01
    #: where no term says what it reads, refine below ``obstacle_margin`` plus this [m]
    clearance_refine: float = 0.04

    def __post_init__(self):
        name = lambda f: f"PlannerConfig.{f}"  # noqa: E731
        for f in ("vehicle_radius", "obstacle_margin"):
            _put(self, f, validate.number(getattr(self, f), name(f), nonneg=True, max=10.0))
        _put(self, "check_dt", validate.number(self.check_dt, name("check_dt"), positive=True, max=MAX_CHECK_DT))
        for f in ("stop_clearance", "bound_clearance"):
            if getattr(self, f) is not None:
                _put(self, f, validate.boolean(getattr(self, f), name(f)))
        _put(self, "stop_window", validate.number(self.stop_window, name("stop_window"), nonneg=True))
        _put(self, "clearance", validate.one_of(self.clearance, name("clearance"), CLEARANCE_MODES))
        _put(self, "clearance_dt", validate.number(self.clearance_dt, name("clearance_dt"), positive=True, max=10.0))
        _put(
            self,
            "clearance_refine",
            validate.number(self.clearance_refine, name("clearance_refine"), nonneg=True, max=100.0),
        )


@dataclass(frozen=True)
class WarmStartConfig:
    """The warm-start candidates MPPI starts from (the cheapest wins)."""

    #: start from the cheapest of several warm starts (else the straight line, or the caller's)
    warm_start_candidates: bool = True
    #: arc lengths [m] along the cost-to-go route of the route candidates (the speed limit's is added)
    route_lookaheads: tuple[float, ...] = (0.5, 1.0, 1.5, 2.5)

    def __post_init__(self):
        _put(
            self,
            "warm_start_candidates",
            validate.boolean(self.warm_start_candidates, "PlannerConfig.warm_start_candidates"),
        )
        _lengths(self, "route_lookaheads")


@dataclass(frozen=True)
class RecoveryConfig:
    """The recovery ladder an infeasible plan escalates through."""

    #: escalate an infeasible plan through the ladder
    recovery: bool = True
    #: MPPI iterations of each stage
    recovery_iters: int = 60
    #: the ladder's multiplier of ``sigma``
    recovery_sigma_scale: float = 3.0
    #: the ladder's multiplier of ``N``
    recovery_samples_scale: int = 4
    #: the short route lookaheads [m] of the last stage
    recovery_lookaheads: tuple[float, ...] = (0.25, 0.5)
    #: the ladder's CPU-time budget [ms]; None: bounded by its iterations only
    recovery_budget_ms: float | None = None

    def __post_init__(self):
        name = lambda f: f"PlannerConfig.{f}"  # noqa: E731
        _put(self, "recovery", validate.boolean(self.recovery, name("recovery")))
        _lengths(self, "recovery_lookaheads")
        _put(self, "recovery_iters", validate.integer(self.recovery_iters, name("recovery_iters"), min=1))
        _put(
            self,
            "recovery_samples_scale",
            validate.integer(self.recovery_samples_scale, name("recovery_samples_scale"), min=1),
        )
        _put(
            self,
            "recovery_sigma_scale",
            validate.number(self.recovery_sigma_scale, name("recovery_sigma_scale"), positive=True),
        )
        if self.recovery_budget_ms is not None:
            _put(
                self,
                "recovery_budget_ms",
                validate.number(self.recovery_budget_ms, name("recovery_budget_ms"), positive=True, max=1e9),
            )


#: section attribute -> its class, in order
SECTIONS = {
    "sampling": SamplingConfig,
    "cost": CostConfig,
    "limits": LimitsConfig,
    "safety": SafetyConfig,
    "warm_start": WarmStartConfig,
    "recovery_ladder": RecoveryConfig,
}
#: flat field name -> its section, in the order of the flat fields of v0.4
_FLAT_ORDER = (
    "P T N n_iter sigma temperature K w_goal w_progress w_obstacle w_risk w_constraint v_max thrust_max "
    "tilt_max body_rate_max vehicle_radius obstacle_margin check_dt goal_metric geodesic_resolution "
    "geodesic_margin w_penetration warm_start_candidates route_lookaheads recovery recovery_iters "
    "recovery_sigma_scale recovery_samples_scale recovery_lookaheads stop_clearance bound_clearance "
    "stop_window tol converge_window ess_ratio sigma_adapt sigma_floor sigma_ceiling elites sigma_start "
    "fallback_samples clearance clearance_dt clearance_refine w_bound recovery_budget_ms"
).split()


class Composed:
    """Settings composed of sections (frozen dataclasses) that still read and build flat: a
    subclass is a ``@dataclass(frozen=True, init=False)`` whose fields are its sections, and sets
    ``SECTIONS`` (field name -> section class) and ``FLAT_ORDER`` (every section field, in the
    order of its flat records). ``Cls(flat_field=..., section=...)``, ``obj.flat_field`` and
    ``dataclasses.replace(obj, flat_field=...)`` all work; a flat field overrides its section's."""

    SECTIONS: dict = {}
    FLAT_ORDER: tuple = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls._section_of = {f.name: s for s, sec in cls.SECTIONS.items() for f in fields(sec)}
        if sorted(cls._section_of) != sorted(cls.FLAT_ORDER):
            raise TypeError(f"{cls.__name__}: every flat field must be in exactly one section")

    def __init__(self, **kwargs):
        name = type(self).__name__
        by_section: dict[str, dict] = {s: {} for s in self.SECTIONS}
        given: dict[str, object] = {}
        for key, value in kwargs.items():
            if key in self.SECTIONS:
                if not isinstance(value, self.SECTIONS[key]):
                    validate.fail(f"{name}.{key}", f"a {self.SECTIONS[key].__name__}", value, TypeError)
                given[key] = value
            elif key in self._section_of:
                by_section[self._section_of[key]][key] = value
            else:
                raise TypeError(f"{name} got an unexpected keyword argument {key!r}")
        for s, cls in self.SECTIONS.items():
            base, changes = given.get(s), by_section[s]
            section = (replace(base, **changes) if changes else base) if base is not None else cls(**changes)
            _put(self, s, section)
            for f in fields(cls):  # the flat view, read as plain attributes (no lookup on the hot path)
                _put(self, f.name, getattr(section, f.name))

    def flat(self) -> dict:
        """Every flat field and its value, in the order of the flat fields (records, run keys)."""
        return {f: getattr(self, f) for f in self.FLAT_ORDER}


@dataclass(frozen=True, init=False)
class PlannerConfig(Composed):
    """Planner parameters; symbols as in the paper. Composed of sections (module doc): give
    sections, flat fields, or both (a flat field overrides its section's value).

    ``PlannerConfig(N=250)``, ``PlannerConfig(sampling=SamplingConfig(N=250))`` and
    ``replace(PlannerConfig(), N=250)`` are the same config; every flat field reads as before
    (``config.N``). Each part of the planner reads its own section."""

    sampling: SamplingConfig
    cost: CostConfig
    limits: LimitsConfig
    safety: SafetyConfig
    warm_start: WarmStartConfig
    recovery_ladder: RecoveryConfig

    SECTIONS = SECTIONS
    FLAT_ORDER = tuple(_FLAT_ORDER)

    @classmethod
    def paper(cls, **overrides) -> PlannerConfig:
        """The paper's setting: P=2, T=2.5 s, N=50, n_iter=200, Sigma=diag(0.15, 0.15, 0) m, the
        Euclidean goal distance, the indicator obstacle term only, one warm start, no recovery,
        no stop- or bound-clearance rule, and the cost's distance at its sample times only."""
        return cls(
            **{
                **dict(
                    P=2,
                    T=2.5,
                    N=50,
                    n_iter=200,
                    sigma=(0.15, 0.15, 0.0),
                    goal_metric="euclidean",
                    w_risk=5.0,
                    w_penetration=0.0,
                    warm_start_candidates=False,
                    recovery=False,
                    stop_clearance=False,
                    bound_clearance=False,
                    clearance="samples",
                ),
                **overrides,
            }
        )

    @classmethod
    def fast(cls, **overrides) -> PlannerConfig:
        """The closed-loop default: the defaults with N=250 x n_iter=16 and lambda=0.01, chosen by
        ``benchmarks/planner_quality.py`` (``docs/results/README.md``, "How the parameters were chosen")."""
        return cls(**{**dict(N=250, n_iter=16, temperature=0.01), **overrides})

    @classmethod
    def anytime(cls, **overrides) -> PlannerConfig:
        """``paper()``'s cost sampled by the anytime loop (issue #22): N=150, lambda=0.01, the
        adaptive spread at 0.5 from twice ``sigma``, 8 fallback samples; ``n_iter=24`` is a cap
        (give ``plan(budget_ms=...)`` or ``plan(max_iters=...)``). Chosen by
        ``benchmarks/anytime.py --part sweep`` on its own seeds."""
        return cls.paper(
            **{
                **dict(N=150, n_iter=24, temperature=0.01, sigma_adapt=0.5, sigma_start=2.0, fallback_samples=8),
                **overrides,
            }
        )

    @classmethod
    def fast_anytime(cls, **overrides) -> PlannerConfig:
        """``fast()`` sampled by the anytime loop: N=150 x n_iter=12, the adaptive spread at 0.3
        from twice ``sigma``, 8 fallback samples (the ``fast-anytime`` preset; not the default:
        more stalls on ``dev``)."""
        return cls.fast(**{**dict(N=150, n_iter=12, sigma_adapt=0.3, sigma_start=2.0, fallback_samples=8), **overrides})

    def for_vehicle(self, vehicle, thrust_authority: float = THRUST_AUTHORITY) -> PlannerConfig:
        """This config with the vehicle's facts: ``vehicle_radius = vehicle.collision_radius`` and
        ``thrust_max = thrust_authority * vehicle.max_acceleration`` (``sim.vehicle.VehicleParams``);
        every other field is kept."""
        try:
            radius, full = vehicle.collision_radius, vehicle.max_acceleration
        except AttributeError:
            validate.fail("vehicle", "an object with collision_radius and max_acceleration", vehicle)
        authority = validate.number(thrust_authority, "thrust_authority", positive=True, max=1.0)
        return replace(self, vehicle_radius=radius, thrust_max=authority * full)

    @property
    def horizon(self) -> float:
        return self.P * self.T

    @property
    def anytime_loop(self) -> bool:
        """The config uses the anytime loop (:func:`torch_mppi.mppi.anytime_mppi`) even when
        ``plan()`` is given no budget, tolerance or iteration cap: ``tol``, ``sigma_adapt`` or
        ``elites`` set."""
        return self.tol is not None or self.sigma_adapt > 0 or self.elites > 0

    @property
    def field_options(self) -> FieldOptions:
        """The cost-to-go grid of this config: ``geodesic_resolution``, ``geodesic_margin`` and
        ``vehicle_radius`` (the cache key of :meth:`torch_mppi.world.World.cost_to_go`)."""
        return FieldOptions(
            resolution=self.geodesic_resolution, margin=self.geodesic_margin, radius=self.vehicle_radius
        )
