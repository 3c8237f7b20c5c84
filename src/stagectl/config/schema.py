"""Pydantic models of a run config. Units are in the field names."""

from __future__ import annotations

from itertools import pairwise
from typing import Annotated, Literal, get_args

from pydantic import BeforeValidator, Field, model_validator

from stagectl.config.can_schema import CanSection
from stagectl.config.strict import (
    NonNegative,
    NonNegativeSeconds,
    Position,
    Positive,
    Seconds,
    Strict,
)
from stagectl.config.web_schema import WebSection
from stagectl.core.generators import GeneratorName


class RunSection(Strict):
    name: str = Field(min_length=1, max_length=80, pattern=r"^[A-Za-z0-9_.\-]+$")
    rate_hz: Annotated[float, Field(ge=10, le=20000)] = 1000.0
    seed: Annotated[int, Field(ge=0)] = 0
    force_ramp_n_per_s: Positive = 200.0
    blend_time_s: Seconds = 0.2
    contact_threshold_n: Positive = 1.0
    start_position_mm: Position = 0.09  # Z where the run begins (+Z presses into the plate)
    start_feed_position_mm: Position = 0.0  # X where the run begins


class ImpedanceSection(Strict):
    mass_n_s2_per_mm: Positive
    damping_n_s_per_mm: Positive
    stiffness_n_per_mm: NonNegative


class FixedGeneratorSection(Strict):
    reference_mm: Position


class AdaptiveGeneratorSection(Strict):
    lambda1: Positive
    lambda2: float  # any sign: only λ1·λ3 > λ2² matters (see generators.py)
    lambda3: Positive
    stiffness_initial_n_per_mm: Positive = 1000.0
    stiffness_min_n_per_mm: Positive = 10.0
    stiffness_max_n_per_mm: Positive = 1.0e6
    location_min_mm: Position = -100.0
    location_max_mm: Position = 100.0

    @model_validator(mode="after")
    def _bounds(self) -> AdaptiveGeneratorSection:
        if self.stiffness_min_n_per_mm >= self.stiffness_max_n_per_mm:
            raise ValueError("stiffness_min_n_per_mm must be below stiffness_max_n_per_mm")
        if self.location_min_mm >= self.location_max_mm:
            raise ValueError("location_min_mm must be below location_max_mm")
        if not (
            self.stiffness_min_n_per_mm
            <= self.stiffness_initial_n_per_mm
            <= self.stiffness_max_n_per_mm
        ):
            raise ValueError("stiffness_initial_n_per_mm must lie within the stiffness bounds")
        return self


class SerajiSection(Strict):
    """Seraji & Colbaugh (1997) direct adaptive force tracking (core/baselines.py)."""

    weight_error: NonNegative = 1.0
    weight_rate_s: NonNegative = 0.0
    delta1_mm_per_n_s: NonNegative = 0.004
    delta2_mm_per_n: NonNegative = 0.0
    alpha1_mm_per_n3_s: NonNegative = 1.0e-7
    alpha2_mm_per_n3: NonNegative = 0.0
    beta1_mm_s_per_n3: NonNegative = 0.0
    beta2_mm_s2_per_n3: NonNegative = 0.0
    kp0_mm_per_n: NonNegative = 2.0e-5
    kv0_mm_s_per_n: NonNegative = 0.0
    derivative_cutoff_hz: Positive = 20.0


class JungSection(Strict):
    """Jung, Hsia & Bonitz (2004): σ as a fraction of its bound b·T/(m + b·T)."""

    # 0.5 of the bound rings (ζ ≈ 0.13 on paper-fig6); 0.1 settles in ~10 s
    sigma_fraction_of_bound: Annotated[float, Field(gt=0, lt=1)] = 0.1


class IntegralSection(Strict):
    gain_mm_per_n_s: Positive = 0.004


class ScheduledSection(Strict):
    """Stiffness-scheduled integral force control (core/scheduled.py)."""

    # the force loop's crossover; its phase margin is 90° − ω_c·τ with τ the loop's
    # delay (about 3 ms at 1 kHz: 47° at 40 Hz, less the second integral's 4°)
    bandwidth_hz: Annotated[float, Field(gt=0, le=100)] = 40.0
    # overestimate first: a k̂_c too high only slows the loop until it has learnt
    stiffness_initial_n_per_mm: Positive = 20000.0
    stiffness_min_n_per_mm: Positive = 1.0
    stiffness_max_n_per_mm: Positive = 1.0e6
    memory_s: Positive = 0.05  # RLS forgetting: λ = exp(−T/memory)
    covariance_max: Positive = 1.0e4
    # it learns this long after first contact and after each move of f_d, then holds
    learn_s: Positive = 0.5
    # k̂_c falls at most by e per fall_time_s: an RLS transient undershoots, and a
    # screw's backlash fakes a soft plate over its play
    fall_time_s: Positive = 0.05
    # the second integral's corner (0: none): a plate rising at a steady rate under the
    # feed leaves no steady error; below the crossover, it costs the loop
    # atan(rate/bandwidth) of phase margin
    rate_bandwidth_hz: Annotated[float, Field(ge=0, le=100)] = 3.0

    @model_validator(mode="after")
    def _bounds(self) -> ScheduledSection:
        if self.rate_bandwidth_hz > 0.5 * self.bandwidth_hz:
            raise ValueError("rate_bandwidth_hz: must be at most half of bandwidth_hz")
        lo, hi = self.stiffness_min_n_per_mm, self.stiffness_max_n_per_mm
        if lo >= hi:
            raise ValueError("stiffness_min_n_per_mm must be below stiffness_max_n_per_mm")
        if not lo <= self.stiffness_initial_n_per_mm <= hi:
            raise ValueError("stiffness_initial_n_per_mm must lie within the stiffness bounds")
        return self


class GeneratorSection(Strict):
    fixed: FixedGeneratorSection
    adaptive: AdaptiveGeneratorSection
    seraji: SerajiSection = SerajiSection()
    jung: JungSection = JungSection()
    integral: IntegralSection = IntegralSection()
    scheduled: ScheduledSection = ScheduledSection()


class DriftSection(Strict):
    """The sensor zero's drift, watched against the command on a still contact
    (core/drift.py). Off by default: a real change of the contact slower than
    time_constant_s would be taken for drift too."""

    compensate: bool = False
    time_constant_s: Annotated[float, Field(gt=0, le=3600)] = 30.0
    settle_s: Annotated[float, Field(gt=0, le=600)] = 2.0
    # a change of the reading this much faster than drift is the contact's (6σ of a
    # 0.05 N sensor's noise): it re-anchors there
    jump_n: Positive = 0.3


class ContactSection(Strict):
    """How the tool goes from free space into contact (core/controller.py).

    ``paper`` is the paper as printed (the ILC learns in free space too);
    ``gated`` learns only in settled contact; ``approach`` also moves in at a
    limited speed and ramps the force up from first contact.
    """

    # "gated" is what every config did before the choice existed
    strategy: Literal["paper", "gated", "approach"] = "gated"
    approach_velocity_mm_per_s: Positive = 0.02
    # the first ramp after contact runs at (the recipe's largest f_d) / force_ramp_s
    force_ramp_s: Seconds = 1.0


class IlcSection(Strict):
    gain_k0_mm_per_n: Positive
    # the ILC's memory holds one cycle: at most 10 s (200 000 samples at 20 kHz)
    cycle_period_s: Annotated[float, Field(gt=0, le=10)] = 0.001
    lead_s: Annotated[float, Field(ge=0, le=10)] = 0.001
    q_cutoff_hz: NonNegative = 0.0
    saturation_mm: Annotated[float, Field(gt=0, le=100)] = 0.1
    settle_s: NonNegativeSeconds = 0.5
    fade_s: NonNegativeSeconds = 0.5
    stiffness_range_n_per_mm: (
        Annotated[list[Positive], Field(min_length=2, max_length=2)] | None
    ) = None
    allow_nonconvergent: bool = False

    @model_validator(mode="after")
    def _lead(self) -> IlcSection:
        if self.lead_s > self.cycle_period_s + 1e-12:
            raise ValueError("lead_s must not exceed cycle_period_s")
        r = self.stiffness_range_n_per_mm
        if r is not None and r[0] > r[1]:
            raise ValueError("stiffness_range_n_per_mm must be [low, high]")
        return self


class ServoSection(Strict):
    """The Z drive and its mechanics (sim/servo.py): a PID position loop around a screw
    axis with viscous, Coulomb and Stribeck friction and the screw's backlash."""

    ideal: bool = False
    rate_hz: Annotated[float, Field(ge=10, le=200000)] = 8000.0
    kp_n_per_mm: Positive = 15000.0
    kd_n_s_per_mm: NonNegative = 30.0
    ki_n_per_mm_s: NonNegative = 0.0
    integral_limit_mm_s: Positive = 1.0
    force_limit_n: Positive = 2000.0
    moving_mass_kg: Positive = 5.0
    rotor_inertia_kg_m2: NonNegative = 6.4e-5
    lead_mm_per_rev: Positive = 10.0
    friction_n_s_per_mm: NonNegative = 0.5
    velocity_limit_mm_per_s: Positive = 50.0
    travel_min_mm: Position = -5.0
    travel_max_mm: Position = 50.0
    # dry friction, F_c + (F_s − F_c)·exp(−(v/v_s)²), sticking below stick_velocity
    coulomb_friction_n: Annotated[float, Field(ge=0, le=1.0e4)] = 0.0
    static_friction_n: Annotated[float, Field(ge=0, le=1.0e4)] = 0.0
    stribeck_velocity_mm_per_s: Annotated[float, Field(gt=0, le=1000)] = 0.1
    stick_velocity_mm_per_s: Annotated[float, Field(gt=0, le=10)] = 1.0e-3
    backlash_mm: Annotated[float, Field(ge=0, le=1)] = 0.0  # the screw's play

    @model_validator(mode="after")
    def _travel(self) -> ServoSection:
        if self.travel_min_mm >= self.travel_max_mm:
            raise ValueError("travel_min_mm must be below travel_max_mm")
        _check_dry_friction(self.coulomb_friction_n, self.static_friction_n)
        return self


def _check_dry_friction(coulomb_n: float, static_n: float) -> None:
    if coulomb_n > 0.0 and static_n == 0.0:
        raise ValueError("static_friction_n: set it too (at least coulomb_friction_n)")
    if static_n < coulomb_n:
        raise ValueError("static_friction_n must be at least coulomb_friction_n")


class ToolSection(Strict):
    """A compliant force sensor and tool (sim/servo.py): the tool's mass on a spring and
    damper below the carriage. The sensor reads the spring's force; the pair resonates
    at √(k/m)/2π free, higher in contact. stiffness 0: a rigid tool (the default)."""

    mass_kg: Annotated[float, Field(gt=0, le=100)] = 0.2
    stiffness_n_per_mm: Annotated[float, Field(ge=0, le=1.0e7)] = 0.0
    damping_n_s_per_mm: Annotated[float, Field(ge=0, le=1.0e4)] = 0.0


class FeedSection(Strict):
    """The X axis: ``stiff`` follows its commanded velocity within the acceleration limit
    (the default); ``dynamic`` is a mass on a position loop (kp, kd) against its own
    friction and the contact's tangential μ·F_n: at a slow feed it can stick and slip."""

    acceleration_mm_per_s2: Positive = 50.0
    model: Literal["stiff", "dynamic"] = "stiff"
    mass_kg: Annotated[float, Field(gt=0, le=1.0e4)] = 10.0
    kp_n_per_mm: Annotated[float, Field(gt=0, le=1.0e7)] = 200.0
    kd_n_s_per_mm: Annotated[float, Field(ge=0, le=1.0e5)] = 5.0
    viscous_friction_n_s_per_mm: Annotated[float, Field(ge=0, le=1.0e4)] = 0.0
    coulomb_friction_n: Annotated[float, Field(ge=0, le=1.0e4)] = 0.0
    static_friction_n: Annotated[float, Field(ge=0, le=1.0e4)] = 0.0
    stribeck_velocity_mm_per_s: Annotated[float, Field(gt=0, le=1000)] = 0.1
    stick_velocity_mm_per_s: Annotated[float, Field(gt=0, le=10)] = 1.0e-3

    @model_validator(mode="after")
    def _friction(self) -> FeedSection:
        _check_dry_friction(self.coulomb_friction_n, self.static_friction_n)
        return self


class StiffnessStep(Strict):
    t_s: Annotated[float, Field(gt=0, le=1.0e7)]
    stiffness_n_per_mm: Positive | None = None
    location_mm: Position | None = None


class ProfileSection(Strict):
    """Piecewise-linear table along X; outside the table the end values hold."""

    x_mm: list[Position] = Field(min_length=1, max_length=100_000)
    value: list[Position] = Field(min_length=1, max_length=100_000)

    @model_validator(mode="after")
    def _table(self) -> ProfileSection:
        if len(self.x_mm) != len(self.value):
            raise ValueError("x_mm and value must have the same length")
        if any(b <= a for a, b in pairwise(self.x_mm)):
            raise ValueError("x_mm must be strictly increasing")
        return self


class ContactLawSection(Strict):
    """The plate's contact law (sim/environment.py): Hunt–Crossley, F = k·δ^n·(1 + α·δ̇) ≥ 0.

    ``environment.stiffness_n_per_mm`` is the plate's tangent stiffness dF/dδ at
    ``reference_force_n`` (what a linear model sees there) whatever n is; for n = 1
    it is k_e itself. A ``material`` makes it a Hertz contact (n = 1.5) of a steel tip
    of ``tip_radius_mm`` on that material, with its stiffness and damping
    (config/materials.py, docs/plant.md); leave environment.stiffness_n_per_mm out then.
    """

    material: Literal["steel", "aluminium", "polymer", "elastomer"] | None = None
    tip_radius_mm: Annotated[float, Field(gt=0, le=1000)] = 5.0
    exponent: Annotated[float, Field(ge=1.0, le=3.0)] | None = None  # 1, or 1.5 with a material
    reference_force_n: Annotated[float, Field(gt=0, le=1.0e5)] = 20.0
    damping_s_per_mm: Annotated[float, Field(ge=0, le=10)] | None = None  # α; a material's

    @property
    def n(self) -> float:
        if self.exponent is not None:
            return self.exponent
        return 1.5 if self.material is not None else 1.0

    @property
    def alpha_s_per_mm(self) -> float:
        if self.damping_s_per_mm is not None:
            return self.damping_s_per_mm
        if self.material is None:
            return 0.0
        from stagectl.config.materials import MATERIALS, hunt_crossley_alpha_s_per_mm

        return hunt_crossley_alpha_s_per_mm(MATERIALS[self.material])


class RoughnessSection(Strict):
    """A band-limited random height along X (seeded): Gaussian, ``rms_mm`` high, with
    wavelengths between the two bounds; it tiles along X every ``length_mm``. Its
    spectrum is flat across the band, or with ``hurst`` self-affine as measured
    surfaces are: power ∝ q^−(1 + 2H) in the wavenumber q (H of 0.7–0.9 for most
    machined and natural surfaces; Persson et al. 2005)."""

    rms_mm: Annotated[float, Field(ge=0, le=1)]
    wavelength_min_mm: Annotated[float, Field(gt=1e-3, le=1.0e4)] = 0.5
    wavelength_max_mm: Annotated[float, Field(gt=1e-3, le=1.0e4)] = 5.0
    length_mm: Annotated[float, Field(gt=0, le=1.0e4)] = 200.0
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0
    hurst: Annotated[float, Field(ge=0, le=1)] | None = None

    @model_validator(mode="after")
    def _band(self) -> RoughnessSection:
        if self.wavelength_min_mm >= self.wavelength_max_mm:
            raise ValueError("wavelength_min_mm must be below wavelength_max_mm")
        if self.length_mm < self.wavelength_max_mm:
            raise ValueError("length_mm must hold the longest wavelength")
        if self.length_mm / (self.wavelength_min_mm / 8.0) > 1_000_000:
            raise ValueError("length_mm: a table of over a million points; shorten it")
        return self


class EnvironmentSection(Strict):
    # the plate's tangent stiffness at contact_law.reference_force_n (k_e for a spring)
    stiffness_n_per_mm: Positive | None = None
    location_mm: Position
    contact_law: ContactLawSection = ContactLawSection()
    roughness: RoughnessSection | None = None
    friction_coefficient: Annotated[float, Field(ge=0, le=2)] = 0.0  # μ, felt by the X axis
    steps: list[StiffnessStep] = Field(default=[], max_length=10_000)
    surface_profile_mm: ProfileSection | None = None
    stiffness_factor: ProfileSection | None = None
    waviness_amplitude_mm: Annotated[float, Field(ge=0, le=100)] = 0.0
    waviness_wavelength_mm: Annotated[float, Field(gt=1e-3, le=1e6)] = 10.0
    plate_x_min_mm: Position | None = None  # the plate's edges; off the plate: no contact
    plate_x_max_mm: Position | None = None

    @model_validator(mode="after")
    def _stiffness(self) -> EnvironmentSection:
        law = self.contact_law
        if law.material is not None:
            from stagectl.config.materials import MATERIALS, hertz_tangent_n_per_mm

            k = hertz_tangent_n_per_mm(
                MATERIALS[law.material], law.tip_radius_mm, law.reference_force_n
            )
            given = self.stiffness_n_per_mm
            # the resolved config (a recording's, the control process's copy) says it again
            if given is not None and abs(given - k) > 1e-9 * k:
                raise ValueError(
                    f"stiffness_n_per_mm: contact_law.material gives it ({k:.6g} N/mm at"
                    f" {law.reference_force_n:g} N); set one of the two"
                )
            object.__setattr__(self, "stiffness_n_per_mm", k)  # resolved: the record says it
        elif self.stiffness_n_per_mm is None:
            raise ValueError("stiffness_n_per_mm: Field required (or a contact_law.material)")
        return self

    @model_validator(mode="after")
    def _steps(self) -> EnvironmentSection:
        times = [s.t_s for s in self.steps]
        if any(b <= a for a, b in pairwise(times)):
            raise ValueError("steps must be in increasing t_s")
        if self.stiffness_factor is not None and min(self.stiffness_factor.value) <= 0:
            raise ValueError("stiffness_factor values must be > 0")
        return self


class SensorSection(Strict):
    # below 1 Hz a sample period would outlast any watchdog; the ring holds latency + 1 sample
    rate_hz: Annotated[float, Field(ge=1, le=200000)] = 1000.0
    latency_s: Annotated[float, Field(ge=0, le=1)] = 0.0
    noise_std_n: NonNegative = 0.0
    bias_n: float = 0.0
    resolution_n: NonNegative = 0.0
    # the zero's drift: a constant rate and a slow thermal swing, A·sin(2πt/P)
    drift_n_per_s: Annotated[float, Field(ge=-10, le=10)] = 0.0
    thermal_amplitude_n: Annotated[float, Field(ge=0, le=1.0e4)] = 0.0
    thermal_period_s: Annotated[float, Field(gt=0, le=1.0e6)] = 600.0
    # creep under load: the reading rises by this share of a steady load with this τ
    creep_fraction: Annotated[float, Field(ge=0, le=0.1)] = 0.0
    creep_time_constant_s: Annotated[float, Field(gt=0, le=1.0e6)] = 60.0


class StageSection(Strict):
    name: str = Field(min_length=1, max_length=80)
    duration_s: Seconds  # nothing is allocated per tick, so a day is only a bound on typos
    force_desired_n: Positive
    generator: GeneratorName
    ilc: bool = False
    feed_velocity_mm_per_s: Annotated[float, Field(ge=-1000, le=1000)] = 0.0


class DriverSection(Strict):
    backend: Literal["sim", "can"] = "sim"


class SafetySection(Strict):
    """Limits the supervisor enforces every tick; any breach stops or retracts the stage.

    +Z moves the tool into the plate. ``retract_position_mm`` is the safe height:
    every fault retracts there, every run ends there, and the tool travels in X
    only at or above it.
    """

    force_max_n: Positive = 100.0
    position_min_mm: Position = -5.0
    position_max_mm: Position = 50.0
    feed_position_min_mm: Position = -1000.0  # X soft limits
    feed_position_max_mm: Position = 1000.0
    velocity_max_mm_per_s: Positive = 5.0
    feed_velocity_max_mm_per_s: Positive = 50.0
    acceleration_max_mm_per_s2: Positive = 5000.0
    tracking_error_max_mm: Positive = 0.05
    sensor_timeout_ticks: Annotated[int, Field(ge=1, le=10000)] = 10
    overrun_streak_max: Annotated[int, Field(ge=1, le=100000)] = 20
    contact_lost_s: Annotated[float, Field(gt=0, le=60)] = 0.05
    retract_position_mm: Position = 0.0
    retract_velocity_mm_per_s: Positive = 2.0
    # What E-stop does after stopping the feed: "lift" the tool to the safe height
    # (removes the pressing force), or "hold" it where it is (no Z motion at all).
    estop: Literal["lift", "hold"] = "lift"

    @model_validator(mode="after")
    def _limits(self) -> SafetySection:
        if self.position_min_mm >= self.position_max_mm:
            raise ValueError("position_min_mm must be below position_max_mm")
        if self.feed_position_min_mm >= self.feed_position_max_mm:
            raise ValueError("feed_position_min_mm must be below feed_position_max_mm")
        if not self.position_min_mm <= self.retract_position_mm <= self.position_max_mm:
            raise ValueError("retract_position_mm must lie within the soft position limits")
        if self.retract_velocity_mm_per_s > self.velocity_max_mm_per_s:
            raise ValueError("retract_velocity_mm_per_s must not exceed velocity_max_mm_per_s")
        return self


class MotionSection(Strict):
    """Positioning moves outside force control: to the start, after a reset, jogs.

    Each goes Z up to the safe height, then X, then Z down; every move towards
    the plate is guarded (it stops when the force passes run.contact_threshold_n),
    rapid at safety.retract_velocity_mm_per_s until ``approach_clearance_mm``
    above its target, then at ``probe_velocity_mm_per_s``.
    """

    probe_velocity_mm_per_s: Positive = 0.1
    approach_clearance_mm: Annotated[float, Field(ge=0, le=1.0e4)] = 0.05
    feed_velocity_mm_per_s: Positive = 10.0  # X positioning speed
    # A move that has not arrived after 1.5 × its planned time plus this is a fault.
    timeout_margin_s: Annotated[float, Field(gt=0, le=600)] = 2.0


def _none_word(value: object) -> object:
    return None if value == "none" else value


class DaemonSection(Strict):
    runs_dir: str = "runs"
    autostart: bool = False  # start the recipe at once (only allowed on the simulator)
    realtime_priority: Annotated[int, Field(ge=0, le=99)] = 50  # SCHED_FIFO; 0 = do not ask
    # pin the control process: a core index, -1 = the last free one, "none" = unpinned
    # (TOML has no null)
    cpu: Annotated[int | None, BeforeValidator(_none_word)] = -1
    flush_interval_s: Annotated[float, Field(gt=0, le=0.25)] = 0.1
    # SIGINT/SIGTERM: the retract gets this long, then the stage stops where it is
    stop_timeout_s: Annotated[float, Field(ge=1, le=30)] = 6.0
    record_lateness: bool = False  # every tick's lateness in /loop/stats (for benchmarks)
    # the control loop spins on the clock this long before each deadline, after its sleep:
    # on time at p50 under SCHED_FIFO for 4 % of a core at 1 kHz; 0 sleeps only (p50 55 µs
    # late, p99 130-160 µs: daemon/timing.py)
    spin_us: Annotated[int, Field(ge=0, le=500)] = 100


class FaultInjection(Strict):
    """A fault the simulated stage injects at ``at_s`` (for tests and demos).

    In ``[sim] faults``: once, at ``at_s`` of the stage's own clock (from the daemon's
    first tick: the first run's time when it starts at once; a run's time in
    `stagectl sim`), which a Reset does not rewind. Injected while the daemon runs
    (the dashboard, the API): from then, and only until that run ends or a Reset.
    """

    at_s: Annotated[float, Field(ge=0, le=1.0e7)]
    kind: Literal[
        "sensor_dropout",
        "drive_fault",
        "force_spike",
        "sensor_nan",
        "stiffness_step",
        "loop_stall",
        "axis_stall",  # the Z drive stops following its target (a jammed axis)
        "stop_ignored",  # the drives do not take a stop: they go on as they were
    ]
    duration_s: NonNegativeSeconds = 0.0
    value: Annotated[float, Field(ge=-1.0e6, le=1.0e6)] = 0.0  # spike force in N, stiffness factor

    @model_validator(mode="after")
    def _stall(self) -> FaultInjection:
        # a stall blocks the control loop itself: longer than 10 s is a hang, not a test
        if self.kind == "loop_stall" and self.duration_s > 10.0:
            raise ValueError("duration_s: a loop_stall lasts at most 10 s")
        if self.kind == "stiffness_step" and self.value <= 0.0:
            raise ValueError("value: a stiffness_step's factor must be > 0")
        return self


#: Fault injections the simulator knows, in the order the dashboard lists them.
INJECTION_KINDS: tuple[str, ...] = get_args(FaultInjection.model_fields["kind"].annotation)
#: What an injection from the dashboard uses where a kind needs a value.
INJECTION_VALUES = {"force_spike": 150.0, "stiffness_step": 2.0}


class SimSection(Strict):
    faults: list[FaultInjection] = []
    # The simulated axes have incremental encoders: each reads from an unknown zero
    # (up to zero_offset_max_mm away, drawn from run.seed) until Home has run. Homing
    # moves Z to its home switch at home_z_mm, then X to its switch at home_x_mm, at
    # homing_speed_mm_per_s; each axis then reads its switch's position there.
    zero_unknown: bool = False
    zero_offset_max_mm: Positive = 50.0
    homing_speed_mm_per_s: Positive = 5.0
    home_z_mm: Position = 0.0  # above the plate: Z homes upward, away from it
    home_x_mm: Position = 0.0


class RunConfig(Strict):
    run: RunSection
    impedance: ImpedanceSection
    generator: GeneratorSection
    ilc: IlcSection
    contact: ContactSection = ContactSection()
    drift: DriftSection = DriftSection()
    servo: ServoSection = ServoSection()
    tool: ToolSection = ToolSection()
    feed: FeedSection = FeedSection()
    environment: EnvironmentSection
    sensor: SensorSection = SensorSection()
    stages: list[StageSection] = Field(min_length=1, max_length=100)
    driver: DriverSection = DriverSection()
    safety: SafetySection = SafetySection()
    motion: MotionSection = MotionSection()
    daemon: DaemonSection = DaemonSection()
    sim: SimSection = SimSection()
    web: WebSection = WebSection()
    can: CanSection | None = None  # required by driver.backend = "can"

    @model_validator(mode="after")
    def _start_at_the_reference(self) -> RunConfig:
        if abs(self.run.start_position_mm - self.generator.fixed.reference_mm) > 1e-9:
            raise ValueError(
                "run.start_position_mm: must equal generator.fixed.reference_mm: it is where"
                " the controller's first command puts the tool"
            )
        return self

    @model_validator(mode="after")
    def _hardware_never_autostarts(self) -> RunConfig:
        from stagectl.config.backends import software_stage

        if self.daemon.autostart and not software_stage(self):
            raise ValueError(
                "daemon.autostart: only allowed on the simulator or the emulated CAN rig:"
                " a hardware config never starts motion without an operator command"
            )
        return self

    @model_validator(mode="after")
    def _backend_needs_its_section(self) -> RunConfig:
        from stagectl.config.backends import backend_of

        section = backend_of(self).section
        if getattr(self, section, None) is None:
            raise ValueError(
                f"{section}: missing: driver.backend = {self.driver.backend!r} needs a"
                f" [{section}] section"
            )
        return self

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.stages)


def _check_backend_names() -> None:
    from stagectl.config.backends import check_names

    check_names(DriverSection.model_fields["backend"].annotation)


_check_backend_names()
