"""Rules across sections: settings that are each valid but contradict one another.

Each would otherwise fault at once or simulate nonsense (a set-point above the
force limit, a start outside the soft limits, a safe height inside the plate).
They hold for ``stagectl sim``, ``stagectl serve`` and, where an operator can
change the value at run time, the API (the supervisor asks :func:`force_reason`).

+Z moves the tool into the plate, so "above" means a smaller Z. Rules about the
plate itself (where its surface is) apply only where the plate is simulated:
on hardware ``[environment]`` is an expectation, and the guarded approach is
what protects the tool.
"""

from __future__ import annotations

import numpy as np

from stagectl.config.backends import software_stage
from stagectl.config.build import FieldError, plate_stiffness_n_per_mm
from stagectl.config.schema import EnvironmentSection, RunConfig


def force_reason(force_desired_n: float, cfg: RunConfig) -> str | None:
    """Why a stage's f_d is not allowed, or None: the one rule for config and commands."""
    limit = cfg.safety.force_max_n
    threshold = cfg.run.contact_threshold_n
    if not force_desired_n <= limit:
        return f"{force_desired_n:g} N exceeds safety.force_max_n = {limit:g} N"
    if not force_desired_n > threshold:
        return (
            f"{force_desired_n:g} N is not above run.contact_threshold_n = {threshold:g} N:"
            " the stage could never tell contact from its own set-point"
        )
    return None


def feed_path_mm(cfg: RunConfig) -> list[float]:
    """X at the start and at the end of each stage (the feed is linear within a stage)."""
    x = [cfg.run.start_feed_position_mm]
    for stage in cfg.stages:
        x.append(x[-1] + stage.feed_velocity_mm_per_s * stage.duration_s)
    return x


def lowest_surface_mm(env: EnvironmentSection, x_lo: float, x_hi: float) -> tuple[float, float]:
    """(Z, X) of the plate's highest point (smallest Z) for X in [x_lo, x_hi], all times."""
    lo = x_lo if env.plate_x_min_mm is None else max(x_lo, env.plate_x_min_mm)
    hi = x_hi if env.plate_x_max_mm is None else min(x_hi, env.plate_x_max_mm)
    if lo > hi:
        return np.inf, x_lo  # the feed never puts the plate under the tool
    locations = [env.location_mm] + [s.location_mm for s in env.steps if s.location_mm is not None]
    xs = np.array([lo, hi])
    profile = env.surface_profile_mm
    if profile is not None:
        inside = [x for x in profile.x_mm if lo <= x <= hi]
        xs = np.concatenate((xs, inside))
        offsets = np.interp(xs, profile.x_mm, profile.value)
    else:
        offsets = np.zeros_like(xs)
    i = int(np.argmin(offsets))
    return min(locations) + float(offsets[i]) - env.waviness_amplitude_mm, float(xs[i])


def check_rules(cfg: RunConfig) -> None:
    """Raise FieldError naming the first field that contradicts another section."""
    run, sf, mo = cfg.run, cfg.safety, cfg.motion
    lowest = min(cfg.stages, key=lambda s: s.force_desired_n)
    if run.contact_threshold_n >= lowest.force_desired_n:
        raise FieldError(
            "run.contact_threshold_n",
            f"{run.contact_threshold_n:g} N must be below every stage's f_d"
            f" ({lowest.name!r} asks {lowest.force_desired_n:g} N): contact could never be"
            " told from the set-point",
        )
    for i, stage in enumerate(cfg.stages):
        why = force_reason(stage.force_desired_n, cfg)
        if why is not None:
            raise FieldError(f"stages[#{i + 1}].force_desired_n", why)
    if not sf.position_min_mm <= run.start_position_mm <= sf.position_max_mm:
        raise FieldError(
            "run.start_position_mm",
            f"{run.start_position_mm:g} mm is outside the soft position limits "
            f"[{sf.position_min_mm:g}, {sf.position_max_mm:g}] mm (safety.position_*_mm)",
        )
    if sf.retract_position_mm > run.start_position_mm:
        raise FieldError(
            "safety.retract_position_mm",
            f"the safe height {sf.retract_position_mm:g} mm is closer to the plate (+Z) than"
            f" run.start_position_mm = {run.start_position_mm:g} mm",
        )
    _check_feed(cfg)
    if mo.probe_velocity_mm_per_s > sf.velocity_max_mm_per_s:
        raise FieldError(
            "motion.probe_velocity_mm_per_s", "must not exceed safety.velocity_max_mm_per_s"
        )
    if cfg.contact.approach_velocity_mm_per_s > sf.velocity_max_mm_per_s:
        raise FieldError(
            "contact.approach_velocity_mm_per_s", "must not exceed safety.velocity_max_mm_per_s"
        )
    _check_estimator(cfg)
    if software_stage(cfg):  # the plate is the simulator's
        _check_simulated_rig(cfg)


def _check_feed(cfg: RunConfig) -> None:
    sf = cfg.safety
    lo, hi = sf.feed_position_min_mm, sf.feed_position_max_mm
    limits = f"[{lo:g}, {hi:g}] mm (safety.feed_position_*_mm)"
    if not lo <= cfg.run.start_feed_position_mm <= hi:
        raise FieldError("run.start_feed_position_mm", f"is outside the X soft limits {limits}")
    if cfg.motion.feed_velocity_mm_per_s > sf.feed_velocity_max_mm_per_s:
        raise FieldError(
            "motion.feed_velocity_mm_per_s", "must not exceed safety.feed_velocity_max_mm_per_s"
        )
    path = feed_path_mm(cfg)
    for i, stage in enumerate(cfg.stages):
        field = f"stages[#{i + 1}].feed_velocity_mm_per_s"
        if abs(stage.feed_velocity_mm_per_s) > sf.feed_velocity_max_mm_per_s:
            raise FieldError(
                field,
                f"exceeds safety.feed_velocity_max_mm_per_s = {sf.feed_velocity_max_mm_per_s:g}",
            )
        if not lo <= path[i + 1] <= hi:
            raise FieldError(
                field,
                f"the feed would reach X = {path[i + 1]:g} mm, outside the X soft limits {limits}",
            )


def _check_estimator(cfg: RunConfig) -> None:
    ad = cfg.generator.adaptive
    k_lo, k_hi = plate_stiffness_n_per_mm(cfg.environment)
    if k_hi > ad.stiffness_max_n_per_mm:
        raise FieldError(
            "generator.adaptive.stiffness_max_n_per_mm",
            f"{ad.stiffness_max_n_per_mm:g} N/mm is below the plate's stiffness (up to"
            f" {k_hi:g} N/mm, [environment]): the estimate would freeze at the bound",
        )
    if k_lo < ad.stiffness_min_n_per_mm:
        raise FieldError(
            "generator.adaptive.stiffness_min_n_per_mm",
            f"{ad.stiffness_min_n_per_mm:g} N/mm is above the plate's stiffness (down to"
            f" {k_lo:g} N/mm, [environment]): the estimate would freeze at the bound",
        )


def _check_simulated_rig(cfg: RunConfig) -> None:
    sf, env, sv = cfg.safety, cfg.environment, cfg.servo
    edges = (env.plate_x_min_mm, env.plate_x_max_mm)
    if edges[0] is not None and edges[1] is not None and edges[0] >= edges[1]:
        raise FieldError("environment.plate_x_max_mm", "must be above plate_x_min_mm")
    # Over the run's own X path. Elsewhere (an operator's X jog) the move itself is
    # guarded: contact while X travels at the safe height is a fault.
    path = feed_path_mm(cfg)
    surface_mm, at_x = lowest_surface_mm(env, min(path), max(path))
    if not sf.retract_position_mm < surface_mm:
        raise FieldError(
            "safety.retract_position_mm",
            f"the safe height {sf.retract_position_mm:g} mm is not clear of the simulated plate:"
            f" its surface comes up to {surface_mm:g} mm at X = {at_x:g} mm",
        )
    if not (sv.travel_min_mm <= sf.position_min_mm and sf.position_max_mm <= sv.travel_max_mm):
        raise FieldError(
            "safety.position_max_mm",
            f"the soft limits [{sf.position_min_mm:g}, {sf.position_max_mm:g}] mm must lie"
            f" within the simulated axis's travel [{sv.travel_min_mm:g}, {sv.travel_max_mm:g}]"
            " mm (servo.travel_*_mm)",
        )
    if not sv.ideal and sf.retract_velocity_mm_per_s > sv.velocity_limit_mm_per_s:
        raise FieldError(
            "safety.retract_velocity_mm_per_s",
            "exceeds the simulated drive's servo.velocity_limit_mm_per_s",
        )
    ticks_per_sample = cfg.run.rate_hz / cfg.sensor.rate_hz
    if sf.sensor_timeout_ticks <= ticks_per_sample:
        raise FieldError(
            "safety.sensor_timeout_ticks",
            f"{sf.sensor_timeout_ticks} ticks is not longer than one sensor sample"
            f" ({ticks_per_sample:g} ticks at sensor.rate_hz = {cfg.sensor.rate_hz:g}):"
            " the watchdog would fire between samples",
        )
