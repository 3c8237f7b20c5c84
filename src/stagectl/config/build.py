"""Turn a validated RunConfig into the core's and the simulator's parameters.

Also the checks that need the models themselves: Γ positive definite (eq 21),
the ILC convergence condition (eq 16), and whether the servo model can run at
the configured rates.
"""

from __future__ import annotations

import math

import numpy as np

from stagectl.config.materials import law_stiffness
from stagectl.config.schema import EnvironmentSection, ProfileSection, RunConfig
from stagectl.core.baselines import (
    BaselineParams,
    JungGains,
    SerajiGains,
    jung_sigma_bound,
)
from stagectl.core.controller import CONTACT_STRATEGIES, ControllerParams, StageSettings
from stagectl.core.convergence import ConvergenceReport, ServoModel, ilc_margin
from stagectl.core.drift import DriftParams
from stagectl.core.generators import GENERATOR_NAMES, AdaptiveGains, check_gain_matrix
from stagectl.core.ilc import design_ilc
from stagectl.core.impedance import design_impedance
from stagectl.core.schedule import Schedule
from stagectl.core.scheduled import ScheduledGains
from stagectl.sim.environment import Environment
from stagectl.sim.sensor import SensorParams
from stagectl.sim.servo import DryFriction, ServoParams, reflected_mass_n_s2_per_mm
from stagectl.sim.stage import FeedParams, StageParams


class FieldError(ValueError):
    """A semantic config error attributed to one dotted field path."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


def period_s(cfg: RunConfig) -> float:
    return 1.0 / cfg.run.rate_hz


def controller_params(cfg: RunConfig) -> ControllerParams:
    ts = period_s(cfg)
    imp = cfg.impedance
    ad = cfg.generator.adaptive
    try:
        check_gain_matrix(ad.lambda1, ad.lambda2, ad.lambda3)
    except ValueError as exc:
        raise FieldError("generator.adaptive.lambda2", str(exc)) from None
    try:
        filt = design_impedance(
            imp.mass_n_s2_per_mm, imp.damping_n_s_per_mm, imp.stiffness_n_per_mm, ts
        )
    except ValueError as exc:
        raise FieldError("impedance.mass_n_s2_per_mm", str(exc)) from None
    il = cfg.ilc
    return ControllerParams(
        filt,
        AdaptiveGains(
            ad.lambda1,
            ad.lambda2,
            ad.lambda3,
            ad.stiffness_initial_n_per_mm,
            ad.stiffness_min_n_per_mm,
            ad.stiffness_max_n_per_mm,
            ad.location_min_mm,
            ad.location_max_mm,
            ts,
        ),
        design_ilc(
            il.gain_k0_mm_per_n,
            il.cycle_period_s,
            il.lead_s,
            il.q_cutoff_hz,
            il.saturation_mm,
            il.settle_s,
            il.fade_s,
            ts,
        ),
        cfg.generator.fixed.reference_mm,
        cfg.run.contact_threshold_n,
        0.5 * cfg.run.contact_threshold_n,
        cfg.run.force_ramp_n_per_s * ts,
        math.exp(-ts / cfg.run.blend_time_s),
        baseline_params(cfg),
        CONTACT_STRATEGIES.index(cfg.contact.strategy),
        cfg.contact.approach_velocity_mm_per_s * ts,
        max(s.force_desired_n for s in cfg.stages) / cfg.contact.force_ramp_s * ts,
        scheduled_gains(cfg),
        DriftParams(
            cfg.drift.compensate,
            math.exp(-ts / cfg.drift.time_constant_s),
            max(1, round(cfg.drift.settle_s / ts)),
            cfg.drift.jump_n,
            math.exp(-ts / DRIFT_AVERAGING_S),
        ),
    )


#: the approach's rise must span this many ticks to tell a stiffness (core/scheduled.py)
TOUCH_MIN_TICKS = 20
#: its estimate is taken this many times over to start from (a noisy f_on/ℓ may undershoot)
TOUCH_MARGIN = 1.5
#: and k̂_c held above this fraction of it while it learns after contact (the RLS's
#: transient undershoots, and on a damped plate a k̂_c near its static value rings)
TOUCH_FLOOR = 0.75
#: f within ±2 % of f_d (the settling band) for 0.3 s: the loop is settled and its
#: estimate stops learning until f_d moves (a hover teaches only a screw's play and
#: stiction; 0.1 s was too short for the RLS on steel, whose drift observer then
#: left 0.24 N on a 10-minute hold, against 0.04 N)
SETTLED_BAND = 0.02
SETTLED_S = 0.3
#: the drift observer compares the force and the command averaged this long
#: (core/drift.py): a sample's noise would stay in its anchor
DRIFT_AVERAGING_S = 0.05


def scheduled_gains(cfg: RunConfig) -> ScheduledGains:
    sc, ts = cfg.generator.scheduled, period_s(cfg)
    return ScheduledGains(
        1.0 - math.exp(-2.0 * math.pi * sc.bandwidth_hz * ts),
        sc.stiffness_initial_n_per_mm,
        sc.stiffness_min_n_per_mm,
        sc.stiffness_max_n_per_mm,
        math.exp(-ts / sc.memory_s),
        sc.covariance_max,
        max(1, round(sc.learn_s / ts)),
        math.exp(-ts / sc.fall_time_s),
        1.0 - math.exp(-2.0 * math.pi * sc.rate_bandwidth_hz * ts),
        cfg.run.contact_threshold_n / 3.0,
        TOUCH_MIN_TICKS,
        TOUCH_MARGIN,
        TOUCH_FLOOR,
        SETTLED_BAND,
        max(1, round(SETTLED_S / ts)),
    )


def baseline_params(cfg: RunConfig) -> BaselineParams:
    ts = period_s(cfg)
    imp = cfg.impedance
    sj = cfg.generator.seraji
    bound = jung_sigma_bound(imp.mass_n_s2_per_mm, imp.damping_n_s_per_mm, ts)
    return BaselineParams(
        SerajiGains(
            sj.weight_error,
            sj.weight_rate_s,
            sj.delta1_mm_per_n_s,
            sj.delta2_mm_per_n,
            sj.alpha1_mm_per_n3_s,
            sj.alpha2_mm_per_n3,
            sj.beta1_mm_s_per_n3,
            sj.beta2_mm_s2_per_n3,
            sj.kp0_mm_per_n,
            sj.kv0_mm_s_per_n,
            math.exp(-2.0 * math.pi * sj.derivative_cutoff_hz * ts),
        ),
        JungGains(
            cfg.generator.jung.sigma_fraction_of_bound * bound,
            imp.damping_n_s_per_mm,
            design_impedance(imp.mass_n_s2_per_mm, imp.damping_n_s_per_mm, 0.0, ts),
        ),
        cfg.generator.integral.gain_mm_per_n_s,
        ts,
    )


def first_settings(cfg: RunConfig) -> StageSettings:
    s = cfg.stages[0]
    return StageSettings(
        s.force_desired_n,
        GENERATOR_NAMES.index(s.generator),
        s.ilc,
        s.feed_velocity_mm_per_s != 0.0,
    )


def schedule(cfg: RunConfig) -> Schedule:
    """The run's stages as arrays indexed by stage number (end ticks exclusive)."""
    ts = period_s(cfg)
    ends = np.cumsum([round(s.duration_s / ts) for s in cfg.stages]).astype(np.int64)
    return Schedule(
        ends,
        np.array([s.force_desired_n for s in cfg.stages]),
        np.array([GENERATOR_NAMES.index(s.generator) for s in cfg.stages], dtype=np.int64),
        np.array([s.ilc for s in cfg.stages], dtype=np.bool_),
        np.array([s.feed_velocity_mm_per_s for s in cfg.stages]),
    )


def _table(profile: ProfileSection | None, default: float) -> tuple[np.ndarray, np.ndarray]:
    if profile is None:
        return np.array([0.0]), np.array([default])
    return np.array(profile.x_mm, dtype=float), np.array(profile.value, dtype=float)


def environment(env: EnvironmentSection) -> Environment:
    """The plate for the simulator. Stiffnesses are given as tangent stiffness at the
    contact law's reference force; the law's own k (N/mm^n) is what the physics uses, so
    a step or a map that scales the tangent by f scales k by f^n."""
    law = env.contact_law
    n = law.n
    times, stiff, loc = [0.0], [plate_k_e(env)], [env.location_mm]
    for step in env.steps:
        times.append(step.t_s)
        stiff.append(step.stiffness_n_per_mm if step.stiffness_n_per_mm is not None else stiff[-1])
        loc.append(step.location_mm if step.location_mm is not None else loc[-1])
    stiff = [law_stiffness(k, n, law.reference_force_n) for k in stiff]
    px, pv = _table(env.surface_profile_mm, 0.0)
    mx, mv = _table(env.stiffness_factor, 1.0)
    if n != 1.0:
        mv = mv**n
    rx0, rdx, heights = roughness_table(env)
    return Environment(
        np.array(times),
        np.array(stiff),
        np.array(loc),
        px,
        pv,
        mx,
        mv,
        env.waviness_amplitude_mm,
        env.waviness_wavelength_mm,
        -math.inf if env.plate_x_min_mm is None else env.plate_x_min_mm,
        math.inf if env.plate_x_max_mm is None else env.plate_x_max_mm,
        float(n),
        law.alpha_s_per_mm,
        rx0,
        rdx,
        heights,
        env.friction_coefficient,
    )


def plate_k_e(env: EnvironmentSection) -> float:
    """The plate's tangent stiffness at the reference force (k_e of a spring): resolved by
    the config (a material computes it), so always there."""
    assert env.stiffness_n_per_mm is not None  # EnvironmentSection._stiffness sees to it
    return env.stiffness_n_per_mm


def roughness_table(env: EnvironmentSection) -> tuple[float, float, np.ndarray]:
    """(x0, dx, heights): a seeded Gaussian height, band-limited by its FFT to the
    wavelengths asked for (shaped to q^−(1/2 + H) in amplitude if self-affine), scaled
    to its rms, on a grid of an eighth of the shortest."""
    r = env.roughness
    if r is None or r.rms_mm == 0.0:
        return 0.0, 1.0, np.zeros(1)
    dx = r.wavelength_min_mm / 8.0
    n = max(16, round(r.length_mm / dx))
    white = np.random.default_rng(r.seed).standard_normal(n)
    spectrum = np.fft.rfft(white)
    wavelength = np.divide(
        n * dx,
        np.arange(spectrum.size),
        where=np.arange(spectrum.size) > 0,
        out=np.full(spectrum.size, np.inf),
    )
    band = (wavelength >= r.wavelength_min_mm) & (wavelength <= r.wavelength_max_mm)
    if r.hurst is not None:
        q_ratio = np.where(band, r.wavelength_max_mm / wavelength, 1.0)  # q / q_min
        spectrum = spectrum * q_ratio ** -(0.5 + r.hurst)
    heights = np.fft.irfft(np.where(band, spectrum, 0.0), n)
    rms = float(np.sqrt(np.mean(heights**2)))
    return 0.0, float(dx), heights * (r.rms_mm / rms) if rms > 0 else heights


def stiffness_range(cfg: RunConfig) -> tuple[float, float]:
    """The k_e range the ILC must converge over: configured, else the environment's."""
    if cfg.ilc.stiffness_range_n_per_mm is not None:
        lo, hi = cfg.ilc.stiffness_range_n_per_mm
        return float(lo), float(hi)
    return plate_stiffness_n_per_mm(cfg.environment)


def plate_stiffness_n_per_mm(env: EnvironmentSection) -> tuple[float, float]:
    """The plate's stiffness range over its steps in time and its map along X."""
    values = [plate_k_e(env)] + [
        s.stiffness_n_per_mm for s in env.steps if s.stiffness_n_per_mm is not None
    ]
    factors = [1.0] if env.stiffness_factor is None else env.stiffness_factor.value
    return min(values) * min(factors), max(values) * max(factors)


def _substeps(cfg: RunConfig, rate_hz: float, field: str) -> int:
    ratio = rate_hz / cfg.run.rate_hz
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9 * ratio:
        raise FieldError(
            field, f"{rate_hz:g} Hz is not a whole multiple of run.rate_hz = {cfg.run.rate_hz:g} Hz"
        )
    return n


#: A compliant tool's own steps per drive step keep ω·h below this (semi-implicit
#: Euler is stable to 2; at 0.5 a resonance keeps its frequency within about 1 %).
TOOL_STEP_OMEGA_H = 0.5
TOOL_SUBSTEPS_MAX = 256


def servo_params(cfg: RunConfig) -> ServoParams:
    sv, tool = cfg.servo, cfg.tool
    n = _substeps(cfg, sv.rate_hz, "servo.rate_hz")
    mass = reflected_mass_n_s2_per_mm(sv.moving_mass_kg, sv.rotor_inertia_kg_m2, sv.lead_mm_per_rev)
    compliant = tool.stiffness_n_per_mm > 0.0
    tool_mass = tool.mass_kg / 1000.0
    tool_steps = 1
    if compliant:
        if tool_mass >= mass:
            raise FieldError(
                "tool.mass_kg", "the tool is part of the moving mass: it must be below it"
            )
        mass -= tool_mass
        omega = math.sqrt((tool.stiffness_n_per_mm + contact_stiffness_max(cfg)) / tool_mass)
        tool_steps = max(1, math.ceil(omega / sv.rate_hz / TOOL_STEP_OMEGA_H))
        if tool_steps > TOOL_SUBSTEPS_MAX:
            raise FieldError(
                "tool.stiffness_n_per_mm",
                f"in contact the tool resonates at {omega / (2 * math.pi):.0f} Hz, too fast to"
                f" simulate at servo.rate_hz = {sv.rate_hz:g} Hz; raise the rate or the mass",
            )
    return ServoParams(
        sv.ideal,
        n,
        1.0 / sv.rate_hz,
        sv.kp_n_per_mm,
        sv.kd_n_s_per_mm,
        sv.ki_n_per_mm_s,
        sv.integral_limit_mm_s,
        sv.force_limit_n,
        mass,
        sv.friction_n_s_per_mm,
        sv.velocity_limit_mm_per_s,
        sv.travel_min_mm,
        sv.travel_max_mm,
        DryFriction(
            sv.coulomb_friction_n,
            sv.static_friction_n,
            sv.stribeck_velocity_mm_per_s,
            sv.stick_velocity_mm_per_s,
        ),
        sv.backlash_mm,
        tool_mass if compliant else 0.0,
        tool.stiffness_n_per_mm,
        tool.damping_n_s_per_mm,
        tool_steps,
    )


def contact_stiffness_max(cfg: RunConfig) -> float:
    """The stiffest the contact gets: the plate's highest k_e, or for a law that stiffens
    with its load, its tangent at safety.force_max_n (beyond that the run faults)."""
    k_max = stiffness_range(cfg)[1]
    law = cfg.environment.contact_law
    if law.n == 1.0:
        return k_max
    growth = (cfg.safety.force_max_n / law.reference_force_n) ** ((law.n - 1.0) / law.n)
    return float(k_max * growth)


def feed_params(cfg: RunConfig) -> FeedParams:
    fd = cfg.feed
    return FeedParams(
        fd.model == "dynamic",
        fd.mass_kg / 1000.0,
        fd.kp_n_per_mm,
        fd.kd_n_s_per_mm,
        fd.viscous_friction_n_s_per_mm,
        DryFriction(
            fd.coulomb_friction_n,
            fd.static_friction_n,
            fd.stribeck_velocity_mm_per_s,
            fd.stick_velocity_mm_per_s,
        ),
    )


def servo_model(cfg: RunConfig) -> ServoModel:
    sp = servo_params(cfg)
    return ServoModel(
        sp.ideal,
        sp.mass_n_s2_per_mm,
        sp.friction_n_s_per_mm,
        sp.kp_n_per_mm,
        sp.kd_n_s_per_mm,
        sp.ki_n_per_mm_s,
    )


def check_servo_rate(cfg: RunConfig) -> float:
    """Spectral radius of the drive loop discretised at servo.rate_hz, at the stiffest contact.

    The drive's PID and the semi-implicit Euler mechanics form a linear map per
    substep; if its spectral radius reaches 1 the model cannot run at that rate.
    """
    sp = servo_params(cfg)
    if sp.ideal:
        return 0.0
    h, m = sp.dt_s, sp.mass_n_s2_per_mm
    ke = contact_stiffness_max(cfg)
    kp, kd, ki, c = sp.kp_n_per_mm, sp.kd_n_s_per_mm, sp.ki_n_per_mm_s, sp.friction_n_s_per_mm
    # state [x, v, integral]; v' = v + h/m·(−kp·x + ki·(I + h·(−x)) − kd·v − ke·x − c·v)
    a_v = np.array([-(kp + ke + ki * h), -(kd + c), ki]) * (h / m)
    a_v[1] += 1.0
    a = np.array([a_v * h + np.array([1.0, 0.0, 0.0]), a_v, [-h, 0.0, 1.0]])
    if ki == 0.0:
        a = a[:2, :2]  # without integral action the integrator state is not in the loop
    radius = float(np.max(np.abs(np.linalg.eigvals(a))))
    if radius >= 1.0:
        raise FieldError(
            "servo.rate_hz",
            f"the servo model is unstable at {sp.dt_s**-1:g} Hz with k_e = {ke:g} N/mm "
            f"(spectral radius {radius:.4f}); raise servo.rate_hz or lower the gains",
        )
    return radius


def sensor_params(cfg: RunConfig) -> SensorParams:
    se = cfg.sensor
    if se.rate_hz > cfg.servo.rate_hz:
        raise FieldError("sensor.rate_hz", "must not exceed servo.rate_hz (the physics rate)")
    period_substeps = max(1, round(cfg.servo.rate_hz / se.rate_hz))
    return SensorParams(
        period_substeps,
        round(se.latency_s * cfg.servo.rate_hz),
        se.noise_std_n,
        se.bias_n,
        se.resolution_n,
        period_substeps / cfg.servo.rate_hz,
        se.drift_n_per_s,
        se.thermal_amplitude_n,
        se.thermal_period_s,
        se.creep_fraction,
        0.0 if se.creep_fraction == 0.0 else -math.expm1(-period_s(cfg) / se.creep_time_constant_s),
    )


def stage_params(cfg: RunConfig) -> StageParams:
    return StageParams(
        servo_params(cfg),
        environment(cfg.environment),
        sensor_params(cfg),
        cfg.feed.acceleration_mm_per_s2,
        period_s(cfg),
        feed_params(cfg),
    )


#: The noise stream is indexed by sample number and wraps: 2^23 draws (64 MiB) last
#: 2.3 h at 1 kHz, and a day-long run allocates no more than an hour-long one.
NOISE_SAMPLES_MAX = 1 << 23


def noise_samples(cfg: RunConfig) -> int:
    """How many draws the sensor's noise stream holds (a run's samples, within bounds)."""
    samples = cfg.duration_s * cfg.sensor.rate_hz + 2
    return int(min(max(samples, 1 << 20), NOISE_SAMPLES_MAX))


def sensor_noise(cfg: RunConfig) -> np.ndarray:
    """The sensor's noise stream: seeded draws, the same for `stagectl sim` and the daemon.

    Both index it by sample number and wrap for long runs; the draws are the
    same for both, so an undisturbed daemon run matches the headless one.
    """
    return np.random.default_rng(cfg.run.seed).standard_normal(noise_samples(cfg))


def convergence(cfg: RunConfig) -> ConvergenceReport:
    il = cfg.ilc
    params = controller_params(cfg)
    imp = cfg.impedance
    return ilc_margin(
        servo_model(cfg),
        (imp.mass_n_s2_per_mm, imp.damping_n_s_per_mm, imp.stiffness_n_per_mm),
        il.gain_k0_mm_per_n,
        params.ilc.cycle_samples,
        il.lead_s,
        params.ilc.q_alpha,
        period_s(cfg),
        cfg.sensor.latency_s,
        stiffness_range(cfg),
    )


def check_convergence(cfg: RunConfig) -> ConvergenceReport:
    report = convergence(cfg)
    uses_ilc = any(s.ilc for s in cfg.stages)
    if uses_ilc and not report.converges and not cfg.ilc.allow_nonconvergent:
        what = (
            f"eq 16 margin {report.eq16_margin:.4f} ≥ 1 at {report.worst_frequency_hz:.1f} Hz"
            if report.cycle_samples > 1
            else f"integral-loop gain margin {report.integral_gain_margin:.3f} ≤ 1"
        )
        raise FieldError(
            "ilc.gain_k0_mm_per_n",
            f"learning does not converge ({what}, k_e = {report.worst_stiffness_n_per_mm:g} N/mm);"
            " set ilc.allow_nonconvergent = true to run anyway",
        )
    return report
