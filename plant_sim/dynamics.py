"""Truck physics: one compiled kernel, vectorised over N vehicles, shared by every shell.

This is the only place the plant's physics is written. The batched environment
(:mod:`plant_sim.env`, N vehicles, wheel-torque actions) and the single-vehicle plant
(:mod:`plant_sim.vehicle`, actuator-level commands for the CAN node) both call
:func:`advance_vehicle` through the entry kernels at the bottom of this file
(``env_step_kernel`` / ``env_step_kernel_parallel`` and ``actuator_kernel``), so they cannot
drift apart. The kernels are numba-compiled for speed (on first use; the machine code is cached in
``__pycache__``). They do no I/O and keep no hidden state: all state is the
structured array described by :data:`STATE_DTYPE`, all constants are in a one-element
array of :data:`PARAM_DTYPE` records (an array, because numba unboxes a bare record ~50x
slower) and a tuple of read-only tables (see :class:`plant_sim.model.PlantModel`).

One control period (``control_period_s``, default 0.1 s) of one vehicle:

1. **Shift request** (-1/0/+1): checked with ``controller.drivetrain.shift_feasibility`` at the
   current speed, a shift in process or the dwell after one (``min_shift_interval_s``) counting
   as busy. Feasible: the shift starts (selected gear changes, driveline opens for
   ``shift_duration_s``). Infeasible: overridden (gear held) and counted, never penalised.
2. **Physics substeps** (``physics_dt_s``, default 10 ms), explicit Euler on eq. (8)::

       M_eff dV/dt = (T_engine->wheel + T_brake) / r_w - (R_r + R_a + R_g)

   * clutch closed (engine speed in the gear >= idle): engine speed = kinematic speed, engine
     torque = request clipped to [motoring(n), full_load(n)], M_eff includes the engine inertia;
   * clutch slipping (launch: below the gear's idle speed): engine held at idle, torque = request
     clipped to [0, full_load(idle)] (an idling engine cannot brake through a slipping clutch);
   * shift in process: no engine torque reaches the wheels, the engine speed moves linearly to
     the target gear's speed (at least idle), M_eff excludes the engine;
   * service brakes: request clipped to the brake capacity; speed never goes negative (no
     rolling back: the brakes hold a stopped truck);
   * fuel: the map at the engine's operating point (0 on overrun).
3. **Traffic and driver**: the lead vehicle advances along the cycle (times a random scale when
   training), the gap and collisions are updated, and the IDM driver sets the next A_des,
   quantised through the pedal mapping (the value the controller reconstructs from EEC2/EBC1).
4. **Episode accumulators** (fuel, squared acceleration error A_des,t - A_e,t+1, shifts,
   overrides, minimum gap, collisions) for :mod:`plant_sim.metrics`.
"""

from __future__ import annotations

import types

import numba
import numpy as np

from controller.actuation import (
    brake_torque_to_xbr_accel,
    engine_to_wheel_torque,
    split_wheel_torque,
    xbr_accel_to_brake_torque,
)
from controller.baseline import inverse_dynamics_wheel_torque_nm, rolling_resistance_acts
from controller.drivetrain import RAD_S_TO_RPM, shift_feasibility
from controller.engine_map import CUTOFF_TOLERANCE_NM
from controller.pedals import accel_to_pedals, pedals_to_accel
from controller.vehicle_spec import road_load_force_n
from plant_sim.driver import idm_accel
from plant_sim.reward import reward_terms, weighted_reward

#: Clutch states (state field ``clutch_state``).
CLUTCH_OPEN = 0  # shift in process
CLUTCH_SLIPPING = 1  # launch below the gear's idle speed, engine at idle
CLUTCH_CLOSED = 2

#: Per-vehicle state. Times in s, speeds in m/s, engine speed in rpm, torques in N·m.
STATE_DTYPE = np.dtype(
    [
        ("time_s", np.float64),  # episode time
        ("step", np.int64),  # control steps taken this episode
        ("position_m", np.float64),  # ego position (distance travelled)
        ("speed_mps", np.float64),  # V_e
        ("accel_mps2", np.float64),  # A_e: mean acceleration over the last control period
        ("gear", np.int64),  # current (engaged, or last engaged during a shift) gear, 1-based
        ("target_gear", np.int64),  # selected gear (target of a shift in process)
        ("shift_timer_s", np.float64),  # remaining torque interruption; > 0 = shift in process
        ("shift_lock_s", np.float64),  # remaining time before a new shift may start
        ("clutch_state", np.int64),  # CLUTCH_OPEN / CLUTCH_SLIPPING / CLUTCH_CLOSED
        ("engine_speed_rpm", np.float64),
        ("engine_torque_nm", np.float64),  # actual net engine torque (last substep)
        ("engine_request_nm", np.float64),  # engine torque request applied this period
        ("brake_torque_nm", np.float64),  # applied service-brake wheel torque (<= 0)
        ("fuel_rate_gps", np.float64),  # mean fuel rate over the last period
        ("lead_position_m", np.float64),
        ("lead_speed_mps", np.float64),
        ("gap_m", np.float64),  # lead position - ego position (bumper to bumper)
        ("grade_rad", np.float64),  # road grade at the ego position
        ("accel_des_mps2", np.float64),  # A_des as reconstructed from the pedals
        ("accel_pedal_pct", np.float64),
        ("brake_pedal_pct", np.float64),
        ("shift_overridden", np.int64),  # 1 if this period's shift request was overridden
        # episode accumulators
        ("fuel_g", np.float64),
        ("sq_accel_error", np.float64),
        ("shifts", np.int64),
        ("overrides", np.int64),
        ("min_gap_m", np.float64),
        ("collisions", np.int64),
        ("collided", np.int64),  # 1 while the gap is <= 0
    ]
)

#: Constants of the kernel (one record). Built by :class:`plant_sim.model.PlantModel`.
PARAM_DTYPE = np.dtype(
    [
        ("physics_dt_s", np.float64),
        ("substeps", np.int64),
        ("control_period_s", np.float64),
        ("shift_duration_s", np.float64),
        ("min_shift_interval_s", np.float64),
        ("mass_kg", np.float64),
        ("gravity_mps2", np.float64),
        ("rolling_coefficient", np.float64),
        ("air_density_kgpm3", np.float64),
        ("drag_area_m2", np.float64),
        ("wheel_radius_m", np.float64),
        ("driveline_efficiency", np.float64),
        ("idle_speed_rpm", np.float64),
        ("max_speed_rpm", np.float64),
        ("governed_no_load_rpm", np.float64),
        ("max_brake_torque_nm", np.float64),
        ("nominal_mass_kg", np.float64),
        ("idm_max_accel_mps2", np.float64),
        ("idm_comfortable_decel_mps2", np.float64),
        ("idm_accel_exponent", np.float64),
        ("idm_time_headway_s", np.float64),
        ("idm_min_gap_m", np.float64),
        ("idm_desired_speed_mps", np.float64),
        ("pedal_accel_full_scale_mps2", np.float64),
        ("pedal_brake_full_scale_mps2", np.float64),
        ("pedal_resolution_pct", np.float64),
        ("lead_knot_interval_s", np.float64),
        ("initial_gap_m", np.float64),
        ("duration_s", np.float64),
        ("cycle_step_s", np.float64),  # sample spacing of a uniformly sampled cycle, else 0
        ("fuel_speed0_rpm", np.float64),
        ("fuel_speed_step_rpm", np.float64),
        ("fuel_torque0_nm", np.float64),
        ("fuel_torque_step_nm", np.float64),
        ("inv_fuel_speed_step", np.float64),  # reciprocals: the substep avoids divisions
        ("inv_fuel_torque_step", np.float64),
        ("inv_wheel_radius", np.float64),
        ("rpm_per_mps_per_ratio", np.float64),  # 1 / r_w * 60 / (2 pi)
        ("reward_accel_error_max_mps2", np.float64),
        ("reward_wheel_torque_max_nm", np.float64),
        ("reward_fuel_rate_max_gps", np.float64),
        ("reward_power_reserve_max_w", np.float64),
        ("w_accel", np.float64),
        ("w_torque", np.float64),
        ("w_fuel", np.float64),
        ("w_shift", np.float64),
        ("w_reserve", np.float64),
        ("terminate_on_collision", np.int64),
        ("driver_brake_authority", np.int64),  # env: the supervisor's brake rules (see below)
        ("gear_decision_steps", np.int64),  # env: shifts allowed every k-th step (mask)
    ]
)

#: Index of each table in the ``tables`` tuple. The torque curves are sampled on the fuel
#: grid's regular speed axis (exact: every curve breakpoint lies on that axis).
T_RATIOS, T_MEFF, T_FULL_LOAD, T_MOTORING, T_FUEL = 0, 1, 2, 3, 4
T_CYCLE_TIME, T_CYCLE_SPEED, T_GRADE_POS, T_GRADE = 5, 6, 7, 8

#: Kernels and per-vehicle steps are ordinary compiled functions. Small helpers are inlined into
#: their callers at numba-IR level: numba does not inline across its own function boundaries, and
#: a call costs ~10 ns, which adds up over ten substeps and a dozen lookups.
_jit = numba.njit(cache=True, error_model="numpy")
_inline = numba.njit(cache=True, inline="always", error_model="numpy")

# The controller's and the driver's elementwise functions, compiled from their own source.
_split_wheel_torque = _inline(split_wheel_torque)
_engine_to_wheel_torque = _inline(engine_to_wheel_torque)
_brake_to_xbr = _inline(brake_torque_to_xbr_accel)
_xbr_to_brake = _inline(xbr_accel_to_brake_torque)
_shift_feasibility = _inline(shift_feasibility)
_accel_to_pedals = _inline(accel_to_pedals)
_pedals_to_accel = _inline(pedals_to_accel)
_road_load = _inline(road_load_force_n)
_inverse_dynamics = _inline(inverse_dynamics_wheel_torque_nm)
_rolling_acts = _inline(rolling_resistance_acts)
_idm = _inline(idm_accel)
_reward_terms = _inline(reward_terms)
_weighted_reward = _inline(weighted_reward)


@_inline
def interp_linear(x, xp, fp):
    """``np.interp`` for one scalar (held constant outside ``xp``), ~15x faster in numba."""
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo = 0
    hi = n - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    return fp[lo] + (x - xp[lo]) / (xp[hi] - xp[lo]) * (fp[hi] - fp[lo])


@_inline
def curve_lookup(speed_rpm, curve, p):
    """Linear lookup of a torque curve sampled on the fuel grid's regular speed axis."""
    n = curve.shape[0]
    f = (speed_rpm - p.fuel_speed0_rpm) * p.inv_fuel_speed_step
    if f <= 0.0:
        return curve[0]
    if f >= n - 1.0:
        return curve[n - 1]
    i = int(f)
    return curve[i] + (f - i) * (curve[i + 1] - curve[i])


@_inline
def full_load_torque(speed_rpm, full_load, p):
    """Full-load net torque (N·m); 0 above the no-load governed speed."""
    if speed_rpm > p.governed_no_load_rpm:
        return 0.0
    return curve_lookup(speed_rpm, full_load, p)


@_inline
def lead_speed(time_s, cycle_time, cycle_speed, knots, row, p):
    """Lead speed: the cycle's speed times the piecewise-linear random scale (knots every
    ``lead_knot_interval_s``, held after the last one); the cycle's last speed is held after its
    end (every shipped cycle ends at rest)."""
    if p.cycle_step_s > 0.0:  # uniformly sampled cycle (all shipped ones): direct index
        f = time_s / p.cycle_step_s
        last_sample = cycle_speed.shape[0] - 1
        if f >= last_sample:
            base = cycle_speed[last_sample]
        else:
            j = int(f)
            base = cycle_speed[j] + (f - j) * (cycle_speed[j + 1] - cycle_speed[j])
    else:
        base = interp_linear(time_s, cycle_time, cycle_speed)
    last = knots.shape[1] - 1
    if last == 0:
        return base * knots[row, 0]
    k = time_s / p.lead_knot_interval_s
    idx = min(int(k), last - 1)
    frac = min(max(k - idx, 0.0), 1.0)
    return base * (knots[row, idx] * (1.0 - frac) + knots[row, idx + 1] * frac)


@_inline
def fuel_rate(speed_rpm, torque_nm, full_load, motoring, grid, p):
    """Fuel rate (g/s): bilinear on the regular grid, torque clipped to full load, 0 on overrun.

    Scalar twin of ``controller.engine_map.EngineMap.fuel_rate_gps`` (tests compare them).
    """
    return fuel_rate_within(
        speed_rpm,
        torque_nm,
        full_load_torque(speed_rpm, full_load, p),
        curve_lookup(speed_rpm, motoring, p),
        grid,
        p,
    )


@_inline
def fuel_rate_within(speed_rpm, torque_nm, full_load_nm, motoring_nm, grid, p):
    """:func:`fuel_rate` with the torque limits at ``speed_rpm`` already looked up."""
    t = min(torque_nm, full_load_nm)
    if t <= motoring_nm + CUTOFF_TOLERANCE_NM:
        return 0.0
    nx, ny = grid.shape
    fx = min(max((speed_rpm - p.fuel_speed0_rpm) * p.inv_fuel_speed_step, 0.0), nx - 1.0)
    fy = min(max((t - p.fuel_torque0_nm) * p.inv_fuel_torque_step, 0.0), ny - 1.0)
    i = min(int(fx), nx - 2)
    j = min(int(fy), ny - 2)
    wx = fx - i
    wy = fy - j
    return (
        grid[i, j] * (1.0 - wx) * (1.0 - wy)
        + grid[i + 1, j] * wx * (1.0 - wy)
        + grid[i, j + 1] * (1.0 - wx) * wy
        + grid[i + 1, j + 1] * wx * wy
    )


@_inline
def kinematic_speed(speed_mps, total_ratio, p):
    """Engine speed (rpm) with the clutch closed at overall ratio ``total_ratio``."""
    return speed_mps * p.rpm_per_mps_per_ratio * total_ratio


@_inline
def power_reserve_max(speed_mps, ratios, full_load, p):
    """Best full-load power (W) at this road speed over the gears inside the speed band."""
    best = 0.0
    for g in range(ratios.shape[0]):
        n = kinematic_speed(speed_mps, ratios[g], p)
        if p.idle_speed_rpm <= n <= p.max_speed_rpm:
            power = full_load_torque(n, full_load, p) * n / RAD_S_TO_RPM
            if power > best:
                best = power
    if best == 0.0:  # below first gear's idle speed: launch at idle
        best = full_load_torque(p.idle_speed_rpm, full_load, p) * p.idle_speed_rpm / RAD_S_TO_RPM
    return best


@_inline
def power_reserve(st, full_load, p):
    """Power (W) the engine could still add at its operating point; 0 while shifting."""
    if st.clutch_state == CLUTCH_OPEN:
        return 0.0
    n = st.engine_speed_rpm
    return (full_load_torque(n, full_load, p) - max(st.engine_torque_nm, 0.0)) * n / RAD_S_TO_RPM


@_inline
def update_drivetrain_state(st, ratios, p):
    """Clutch state and engine speed from the current speed and gear (not during a shift)."""
    if st.shift_timer_s > 0.0:
        st.clutch_state = CLUTCH_OPEN
        return
    n = kinematic_speed(st.speed_mps, ratios[st.gear - 1], p)
    if n >= p.idle_speed_rpm:
        st.clutch_state = CLUTCH_CLOSED
        st.engine_speed_rpm = n
    else:
        st.clutch_state = CLUTCH_SLIPPING
        st.engine_speed_rpm = p.idle_speed_rpm


@_inline
def grade_at(position_m, grade_pos, grade):
    """Road grade (rad) at ``position_m``."""
    if grade_pos.shape[0] == 1:
        return grade[0]
    return interp_linear(position_m, grade_pos, grade)


@_inline
def driver_update(st, p):
    """IDM demand at the current state, through the pedals (the reconstructed A_des)."""
    raw = _idm(
        st.speed_mps,
        st.lead_speed_mps,
        st.gap_m,
        p.idm_max_accel_mps2,
        p.idm_comfortable_decel_mps2,
        p.idm_accel_exponent,
        p.idm_time_headway_s,
        p.idm_min_gap_m,
        p.idm_desired_speed_mps,
    )
    acc, brk = _accel_to_pedals(
        raw, p.pedal_accel_full_scale_mps2, p.pedal_brake_full_scale_mps2, p.pedal_resolution_pct
    )
    st.accel_pedal_pct = acc
    st.brake_pedal_pct = brk
    st.accel_des_mps2 = _pedals_to_accel(
        acc, brk, p.pedal_accel_full_scale_mps2, p.pedal_brake_full_scale_mps2
    )


@_inline
def reset_vehicle(st, p, tables, knots, row):
    """Put one vehicle at the start of the cycle: both at rest, ``initial_gap_m`` apart."""
    ratios, _meff, full_load, motoring, fuel_grid, cyc_t, cyc_v, grade_pos, grade = tables
    st.time_s = 0.0
    st.step = 0
    st.position_m = 0.0
    st.speed_mps = 0.0
    st.accel_mps2 = 0.0
    st.gear = 1
    st.target_gear = 1
    st.shift_timer_s = 0.0
    st.shift_lock_s = 0.0
    st.engine_torque_nm = 0.0
    st.engine_request_nm = 0.0
    st.brake_torque_nm = 0.0
    st.shift_overridden = 0
    update_drivetrain_state(st, ratios, p)
    st.fuel_rate_gps = fuel_rate(st.engine_speed_rpm, 0.0, full_load, motoring, fuel_grid, p)
    st.lead_position_m = p.initial_gap_m
    st.lead_speed_mps = lead_speed(0.0, cyc_t, cyc_v, knots, row, p)
    st.gap_m = st.lead_position_m - st.position_m
    st.grade_rad = grade_at(0.0, grade_pos, grade)
    driver_update(st, p)
    st.fuel_g = 0.0
    st.sq_accel_error = 0.0
    st.shifts = 0
    st.overrides = 0
    st.min_gap_m = st.gap_m
    st.collisions = 0
    st.collided = 0


@_inline
def advance_vehicle(st, engine_request_nm, brake_request_nm, gear_request, p, tables, knots, row):
    """Advance one vehicle by one control period (see the module docstring).

    ``engine_request_nm``: net engine torque request (TSC1); ``brake_request_nm``: service-brake
    wheel torque (<= 0, from XBR); ``gear_request``: -1, 0 or +1.
    """
    ratios, meff, full_load, motoring, fuel_grid, cyc_t, cyc_v, grade_pos, grade_tab = tables
    n_gears = ratios.shape[0]
    speed_start = st.speed_mps
    accel_des = st.accel_des_mps2

    # 1. shift request
    st.shift_overridden = 0
    if gear_request != 0:
        down_ok, up_ok = _shift_feasibility(
            st.speed_mps,
            st.gear,
            st.shift_lock_s > 0.0,
            ratios,
            p.wheel_radius_m,
            p.idle_speed_rpm,
            p.max_speed_rpm,
        )
        ok = down_ok if gear_request < 0 else up_ok
        if ok:
            st.target_gear = min(max(st.gear + (1 if gear_request > 0 else -1), 1), n_gears)
            st.shift_timer_s = p.shift_duration_s
            st.shift_lock_s = p.shift_duration_s + p.min_shift_interval_s
            st.clutch_state = CLUTCH_OPEN
            st.shifts += 1
        else:
            st.overrides += 1
            st.shift_overridden = 1
    st.engine_request_nm = engine_request_nm
    brake = max(min(brake_request_nm, 0.0), -p.max_brake_torque_nm)
    st.brake_torque_nm = brake

    # 2. physics substeps
    dt = p.physics_dt_s
    fuel_g = 0.0
    static_grade = np.nan
    static_force = 0.0
    for _ in range(p.substeps):
        v = st.speed_mps
        st.shift_lock_s = max(st.shift_lock_s - dt, 0.0)
        if st.shift_timer_s > 0.0:
            n_sync = max(kinematic_speed(v, ratios[st.target_gear - 1], p), p.idle_speed_rpm)
            frac = min(dt / st.shift_timer_s, 1.0)
            st.engine_speed_rpm += (n_sync - st.engine_speed_rpm) * frac
            engine_torque = 0.0
            wheel_from_engine = 0.0
            m_eff = meff[st.target_gear - 1, 0]
            t_max = full_load_torque(st.engine_speed_rpm, full_load, p)
            t_min = curve_lookup(st.engine_speed_rpm, motoring, p)
            st.shift_timer_s -= dt
            if st.shift_timer_s <= 1e-9:
                st.shift_timer_s = 0.0
                st.gear = st.target_gear
        else:
            update_drivetrain_state(st, ratios, p)
            ratio = ratios[st.gear - 1]
            n = st.engine_speed_rpm
            t_max = full_load_torque(n, full_load, p)
            t_min = curve_lookup(n, motoring, p)
            if st.clutch_state == CLUTCH_CLOSED:
                engine_torque = min(max(engine_request_nm, t_min), t_max)
                wheel_from_engine = _engine_to_wheel_torque(
                    engine_torque, ratio, p.driveline_efficiency
                )
                m_eff = meff[st.gear - 1, 1]
            else:
                engine_torque = min(max(engine_request_nm, 0.0), t_max)
                wheel_from_engine = engine_torque * ratio * p.driveline_efficiency
                m_eff = meff[st.gear - 1, 0]
        grade = grade_at(st.position_m, grade_pos, grade_tab)
        if grade != static_grade:  # rolling + grade force: trig only when the grade changes
            static_grade = grade
            static_force = _road_load(
                0.0,
                grade,
                1.0,
                p.mass_kg,
                p.gravity_mps2,
                p.rolling_coefficient,
                p.air_density_kgpm3,
                p.drag_area_m2,
            )
        resistance = static_force + _road_load(
            v,
            0.0,
            0.0,
            p.mass_kg,
            p.gravity_mps2,
            p.rolling_coefficient,
            p.air_density_kgpm3,
            p.drag_area_m2,
        )
        accel = ((wheel_from_engine + brake) * p.inv_wheel_radius - resistance) / m_eff
        v_new = max(v + accel * dt, 0.0)
        st.position_m += 0.5 * (v + v_new) * dt
        st.speed_mps = v_new
        st.engine_torque_nm = engine_torque
        fuel_g += (
            fuel_rate_within(st.engine_speed_rpm, engine_torque, t_max, t_min, fuel_grid, p) * dt
        )
    update_drivetrain_state(st, ratios, p)

    # 3. traffic and driver
    period = p.control_period_s
    st.step += 1
    st.time_s = st.step * period
    st.accel_mps2 = (st.speed_mps - speed_start) / period
    lead_new = lead_speed(st.time_s, cyc_t, cyc_v, knots, row, p)
    st.lead_position_m += 0.5 * (st.lead_speed_mps + lead_new) * period
    st.lead_speed_mps = lead_new
    st.gap_m = st.lead_position_m - st.position_m
    st.grade_rad = grade_at(st.position_m, grade_pos, grade_tab)
    if st.gap_m <= 0.0:
        if st.collided == 0:
            st.collisions += 1
        st.collided = 1
    else:
        st.collided = 0
    st.min_gap_m = min(st.min_gap_m, st.gap_m)
    driver_update(st, p)

    # 4. accumulators
    st.fuel_rate_gps = fuel_g / period
    st.fuel_g += fuel_g
    err = accel_des - st.accel_mps2
    st.sq_accel_error += err * err


@_inline
def write_observation(st, i, obs_out, mask_out, ratios, p):
    """Row ``i`` of obs = [V_e, A_e, A_des, selected gear] and mask = (down, hold, up).

    Writes through 2-D indices (a row view would cost a reference-count round trip per call).
    """
    obs_out[i, 0] = st.speed_mps
    obs_out[i, 1] = st.accel_mps2
    obs_out[i, 2] = st.accel_des_mps2
    obs_out[i, 3] = st.target_gear
    down_ok, up_ok = _shift_feasibility(
        st.speed_mps,
        st.gear,
        st.shift_lock_s > 0.0,
        ratios,
        p.wheel_radius_m,
        p.idle_speed_rpm,
        p.max_speed_rpm,
    )
    if p.gear_decision_steps > 1 and st.step % p.gear_decision_steps != 0:
        down_ok = False  # not a gear decision step of the policy: hold only
        up_ok = False
    mask_out[i, 0] = down_ok
    mask_out[i, 1] = True
    mask_out[i, 2] = up_ok


@_inline
def split_wheel_torque_at(st, wheel_torque_nm, ratios, motoring, p):
    """The controller's wheel-torque -> (engine request, brake torque) split at the current
    state, including the XBR round trip through the nominal mass (what goes over CAN)."""
    engaged = 1.0 if st.clutch_state == CLUTCH_CLOSED else 0.0
    engine, brake = _split_wheel_torque(
        wheel_torque_nm,
        ratios[st.gear - 1],
        curve_lookup(st.engine_speed_rpm, motoring, p),
        p.driveline_efficiency,
        engaged,
    )
    xbr = _brake_to_xbr(brake, p.nominal_mass_kg, p.wheel_radius_m)
    return engine, _xbr_to_brake(xbr, p.nominal_mass_kg, p.wheel_radius_m)


@_inline
def driver_wheel_torque_at(st, meff, p):
    """The driver's (baseline's) wheel torque for the current A_des: the baseline's inverse
    dynamics (``controller.baseline.baseline_wheel_torque_nm``) with the kernel's vehicle, in the
    selected gear as the observation reports it. What "no brake override" applies on the CAN
    node."""
    engaged = 1 if st.clutch_state == CLUTCH_CLOSED else 0
    force = _road_load(
        st.speed_mps,
        st.grade_rad,
        _rolling_acts(st.speed_mps, st.accel_des_mps2),
        p.mass_kg,
        p.gravity_mps2,
        p.rolling_coefficient,
        p.air_density_kgpm3,
        p.drag_area_m2,
    )
    return _inverse_dynamics(
        st.accel_des_mps2, meff[st.target_gear - 1, engaged], force, p.wheel_radius_m
    )


@_inline
def apply_brake_authority(st, engine, brake, meff, ratios, motoring, p):
    """The supervisor's brake rules (``paper`` limits) applied to a policy's split, so a policy
    trained here meets the authority it has on the bus:

    * accelerator pressed: no service-brake demand of the controller's (XBR is not sent);
    * brake pedal pressed: the driver's pedal brakes (XBR is not sent) and the engine torque
      may not exceed the driver's demand (no positive authority while the driver brakes);
    * otherwise the policy's split stands.
    """
    if st.brake_pedal_pct > 0.0:
        e_drv, b_drv = split_wheel_torque_at(
            st, driver_wheel_torque_at(st, meff, p), ratios, motoring, p
        )
        return min(engine, e_drv), b_drv
    if st.accel_pedal_pct > 0.0:
        return engine, 0.0
    return engine, brake


# ------------------------------------------------------------------------------- kernels
@_jit
def reset_kernel(state, rows, params, tables, knots, obs_out, mask_out):
    """Reset the vehicles listed in ``rows`` and write their observations."""
    p = params[0]
    ratios = tables[T_RATIOS]
    for k in range(rows.shape[0]):
        i = rows[k]
        reset_vehicle(state[i], p, tables, knots, i)
        write_observation(state[i], i, obs_out, mask_out, ratios, p)


@_jit
def actuator_kernel(
    state, engine_request_nm, brake_request_nm, gear_request, params, tables, knots
):
    """Advance every vehicle one period from actuator-level commands (the CAN node's path)."""
    p = params[0]
    for i in range(state.shape[0]):
        advance_vehicle(
            state[i],
            engine_request_nm[i],
            brake_request_nm[i],
            gear_request[i],
            p,
            tables,
            knots,
            i,
        )


@_jit
def split_kernel(state, wheel_torque_nm, params, tables, engine_out, brake_out):
    """:func:`split_wheel_torque_at` for every vehicle (tests and the CAN node's helpers)."""
    p = params[0]
    ratios = tables[T_RATIOS]
    motoring = tables[T_MOTORING]
    for i in range(state.shape[0]):
        engine_out[i], brake_out[i] = split_wheel_torque_at(
            state[i], wheel_torque_nm[i], ratios, motoring, p
        )


def _env_step_loop(
    state,
    wheel_torque_nm,
    gear_cmd,
    params,
    tables,
    knots,
    obs_out,
    mask_out,
    reward_out,
    terms_out,
    terminated_out,
    truncated_out,
):
    """One environment step for every vehicle: split, advance, reward (eq. 7), observe.

    The loop body is written out here rather than in an inlined helper: numba's IR inlining of a
    function this size made the loop ~1.7x slower. Compiled twice (see below); the record ``p`` is
    taken inside the loop because a record captured by a parallel loop does not lower.
    """
    ratios = tables[T_RATIOS]
    meff = tables[T_MEFF]
    full_load = tables[T_FULL_LOAD]
    motoring = tables[T_MOTORING]
    for i in numba.prange(state.shape[0]):
        p = params[0]
        st = state[i]
        t_max = p.reward_wheel_torque_max_nm
        torque = min(max(wheel_torque_nm[i], -t_max), t_max)
        engine, brake = split_wheel_torque_at(st, torque, ratios, motoring, p)
        if p.driver_brake_authority:
            engine, brake = apply_brake_authority(st, engine, brake, meff, ratios, motoring, p)
        accel_des = st.accel_des_mps2
        selected = st.target_gear
        advance_vehicle(st, engine, brake, gear_cmd[i], p, tables, knots, i)
        terms = _reward_terms(
            accel_des,
            st.accel_mps2,
            torque,
            st.fuel_rate_gps,
            selected,
            st.target_gear,
            power_reserve_max(st.speed_mps, ratios, full_load, p),
            power_reserve(st, full_load, p),
            p.reward_accel_error_max_mps2,
            t_max,
            p.reward_fuel_rate_max_gps,
            p.reward_power_reserve_max_w,
        )
        for k in range(5):
            terms_out[i, k] = terms[k]
        reward_out[i] = _weighted_reward(
            terms, p.w_accel, p.w_torque, p.w_fuel, p.w_shift, p.w_reserve
        )
        write_observation(st, i, obs_out, mask_out, ratios, p)
        terminated_out[i] = p.terminate_on_collision != 0 and st.collided != 0
        truncated_out[i] = (not terminated_out[i]) and st.time_s >= p.duration_s - 1e-9


def _renamed(func, name: str):
    """A copy of ``func`` under another name: numba's cache keys compiled code by the function's
    qualified name and ignores ``parallel``, so the two variants need distinct names."""
    copy = types.FunctionType(func.__code__, func.__globals__, name, func.__defaults__)
    copy.__qualname__ = name
    copy.__doc__ = func.__doc__
    return copy


#: One step of every vehicle, one thread (``prange`` runs as ``range``).
env_step_kernel = _jit(_renamed(_env_step_loop, "env_step_kernel"))
#: The same source, vehicles spread over numba's thread pool; bit-identical results.
env_step_kernel_parallel = numba.njit(cache=True, parallel=True, error_model="numpy")(
    _renamed(_env_step_loop, "env_step_kernel_parallel")
)
