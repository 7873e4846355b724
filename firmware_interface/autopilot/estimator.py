"""State estimation from the HIL sensors only (PROTOCOLS.md section 1; never the plant's truth).

Attitude: a nonlinear complementary filter on SO(3) (Mahony, Hamel, Pflimlin 2008): the gyro is
integrated, the accelerometer's gravity direction corrects roll and pitch and the magnetometer
corrects yaw only, with a gyro-bias integral. The accelerometer measures specific force, which
equals -g only when the vehicle does not accelerate; in static contact the contact force is
part of the balance and the reading is still -g, but while accelerating it is not. So in flight
the tilt reference is GPS-aided (as ArduPilot's DCM does): the accelerometer rotated to NED and
integrated over a 1 s window must equal the GPS velocity change minus gravity, and the mismatch
is the tilt error; before arming (at rest) and without GPS the gravity direction is used, gated
on | |a| - g | and on the rotation rate. The accelerometer's level offsets and the gyro bias
come from the boot calibration at rest (``BootCalibration``).

Position / velocity: per NED axis a third-order complementary filter (position, velocity,
accelerometer bias) driven by the accelerometer rotated to NED (specific force + gravity, which
includes contact forces, so it stays right in contact) and corrected by GPS position and
velocity (or motion-capture ODOMETRY) and by the barometer for the vertical channel.

Frames: NED world, FRD body, quaternion (w, x, y, z) rotating FRD vectors into NED. Plain float
arithmetic: at 250 Hz numpy's per-call overhead would dominate these 3-vectors.
"""

from __future__ import annotations

import math
from collections import deque

from firmware_interface.frames import geodetic_to_ned, isa_altitude_m

__all__ = ["AttitudeEstimator", "BootCalibration", "PositionEstimator", "quat_to_rot9"]

# The accelerometer's tilt correction is trusted only when the specific force is within this
# fraction of g (the vehicle is then close to unaccelerated) and the rotation is slow.
_ACC_GATE_FRAC = 0.1
_RATE_GATE_RAD_S = 1.5
# While landed and disarmed the filter uses fast gains for the initial alignment (PX4 does a
# similar fast tilt alignment before arming) so the gyro bias is learned before take-off.
_ALIGN_KP = 5.0
_ALIGN_KI = 2.0
_GPS_WINDOW_US = 1_000_000  # GPS-aided tilt: compare velocity changes over this window
_GPS_AID_HOLD_US = 500_000  # fall back to the gravity reference when GPS stops this long
_MAG_FLIGHT_WEIGHT = 0.1  # magnetometer heading weight in flight relative to the tilt reference
_FLIGHT_BIAS_GATE2 = 0.15**2  # (m/s^2)^2: free-flight accelerometer x / y bias tracking gate
_FLIGHT_BIAS_TAU_S = 4.0
_GYRO_BIAS_MAX = 0.05  # rad/s: bound of the bias estimate (turn-on bias is below 8.7e-3)


_PI = math.pi
_TWO_PI = 2.0 * math.pi
_RATE_GATE2 = _RATE_GATE_RAD_S * _RATE_GATE_RAD_S


def _wrap_pi(a: float) -> float:
    return (a + _PI) % _TWO_PI - _PI


class AttitudeEstimator:
    """Complementary filter; ``q`` (w, x, y, z) is R_NED_FRD, ``omega_frd`` the bias-free rate."""

    def __init__(
        self, mag_field_ned_gauss: tuple[float, float, float], g: float, gain: float
    ) -> None:
        self.g = g
        self.kp = gain
        # Critically damped bias loop: s^2 + kp s + ki with ki = kp^2 / 4.
        self.ki = 0.25 * gain * gain
        self.declination = math.atan2(mag_field_ned_gauss[1], mag_field_ned_gauss[0])
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.bias = [0.0, 0.0, 0.0]
        self.omega_frd = (0.0, 0.0, 0.0)
        self.initialized = False
        self.fast_align = True
        self.align_time_s = 0.0
        self.acc_used = False
        # GPS-aided tilt reference (DCM style): the rotated accelerometer integrated over a
        # window must equal the GPS velocity change minus gravity; the mismatch is a tilt error.
        self.s_ned = [0.0, 0.0, 0.0]  # running integral of R f dt (NED)
        self._win: deque[tuple[int, tuple[float, float, float], tuple[float, float, float]]] = (
            deque()
        )
        self.delta_ned = (0.0, 0.0)  # tilt correction (NED x, y), rad-ish, from the last window
        self.gps_aided_until_us = -1
        self.t_us = 0

    def set_gain(self, gain: float) -> None:
        self.kp = gain
        self.ki = 0.25 * gain * gain

    def initialize(
        self, accel_frd: tuple[float, float, float], mag_frd: tuple[float, float, float] | None
    ) -> None:
        """Roll and pitch from the gravity direction, yaw from the horizontal field."""
        fx, fy, fz = accel_frd
        roll = math.atan2(-fy, -fz)
        pitch = math.atan2(fx, math.sqrt(fy * fy + fz * fz))
        yaw = 0.0
        if mag_frd is not None:
            mx, my, mz = mag_frd
            cr, sr = math.cos(roll), math.sin(roll)
            cp, sp = math.cos(pitch), math.sin(pitch)
            # m_level = Ry(pitch) Rx(roll) m_body (undo the tilt of R = Rz Ry Rx).
            ly = cr * my - sr * mz
            lx = cp * mx + sp * (sr * my + cr * mz)
            yaw = _wrap_pi(self.declination - math.atan2(ly, lx))
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        self.q = (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )
        self.initialized = True

    def update(
        self,
        dt: float,
        gyro_frd: tuple[float, float, float],
        accel_frd: tuple[float, float, float],
        mag_frd: tuple[float, float, float] | None,
    ) -> None:
        if not self.initialized:
            self.initialize(accel_frd, mag_frd)
            return
        w, x, y, z = self.q
        b = self.bias
        gx = gyro_frd[0] - b[0]
        gy = gyro_frd[1] - b[1]
        gz = gyro_frd[2] - b[2]
        fast_align = self.fast_align
        if fast_align:
            kp, ki = _ALIGN_KP, _ALIGN_KI
            self.align_time_s += dt
        else:
            kp, ki = self.kp, self.ki
        # Estimated "down" in the body: third row of R_NED_FRD.
        dx = 2.0 * (x * z - w * y)
        dy = 2.0 * (y * z + w * x)
        dz = w * w - x * x - y * y + z * z
        # The first two rows of R_NED_FRD (row-major from q), computed once for the uses below.
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        ex = ey = ez = 0.0
        fx, fy, fz = accel_frd
        # Integrate R f for the GPS-aided reference.
        sn = self.s_ned
        sn[0] += (r00 * fx + r01 * fy + r02 * fz) * dt
        sn[1] += (r10 * fx + r11 * fy + r12 * fz) * dt
        sn[2] += (dx * fx + dy * fy + dz * fz) * dt
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        rate2 = gx * gx + gy * gy + gz * gz
        # On the ground before arming the vehicle is at rest: gravity is the better reference.
        gps_aided = not fast_align and self.t_us <= self.gps_aided_until_us
        if gps_aided:
            # World-frame tilt correction delta, into the body: omega_c = R^T delta.
            ddx, ddy = self.delta_ned
            ex = r00 * ddx + r10 * ddy
            ey = r01 * ddx + r11 * ddy
            ez = r02 * ddx + r12 * ddy
        g = self.g
        acc_used = self.acc_used = (
            not gps_aided and fn > 0.0 and abs(fn - g) < _ACC_GATE_FRAC * g and rate2 < _RATE_GATE2
        )
        if acc_used:
            # Measured down = -f / |f|; correction e = v_meas x v_est moves the estimate to it.
            mx_, my_, mz_ = -fx / fn, -fy / fn, -fz / fn
            ex = my_ * dz - mz_ * dy
            ey = mz_ * dx - mx_ * dz
            ez = mx_ * dy - my_ * dx
        if mag_frd is not None:
            bx, by, bz = mag_frd
            # Field in NED through the estimate; only its horizontal heading is used.
            n_ = r00 * bx + r01 * by + r02 * bz
            e_ = r10 * bx + r11 * by + r12 * bz
            if n_ * n_ + e_ * e_ > 1e-8:
                # _wrap_pi written out (a call less per magnetometer sample)
                herr = (math.atan2(e_, n_) - self.declination + _PI) % _TWO_PI - _PI
                if not fast_align:
                    # In flight a tilt error of d leaks d tan(inclination) (~2 d here) into the
                    # magnetic heading; the gyro (its bias calibrated at rest) holds yaw better
                    # over a flight, so the magnetometer only trims it slowly.
                    herr *= _MAG_FLIGHT_WEIGHT
                # A yaw too large by herr is undone by a rotation -herr about NED down.
                ex -= herr * dx
                ey -= herr * dy
                ez -= herr * dz
        if ki > 0.0:
            kd = ki * dt
            b0, b1, b2 = b[0] - kd * ex, b[1] - kd * ey, b[2] - kd * ez
            # clamp written out: min/max builtins cost more than the arithmetic here
            lim = _GYRO_BIAS_MAX
            b[0] = lim if b0 > lim else (-lim if b0 < -lim else b0)
            b[1] = lim if b1 > lim else (-lim if b1 < -lim else b1)
            b[2] = lim if b2 > lim else (-lim if b2 < -lim else b2)
        self.omega_frd = (gx, gy, gz)
        wx = gx + kp * ex
        wy = gy + kp * ey
        wz = gz + kp * ez
        h = 0.5 * dt
        nw = w + h * (-x * wx - y * wy - z * wz)
        nx = x + h * (w * wx + y * wz - z * wy)
        ny = y + h * (w * wy - x * wz + z * wx)
        nz = z + h * (w * wz + x * wy - y * wx)
        inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        self.q = (nw * inv, nx * inv, ny * inv, nz * inv)

    def gps_velocity(self, t_us: int, vel_ned: tuple[float, float, float], g: float) -> None:
        """A GPS velocity fix: compare Delta v - g Delta t with the integrated R f over ~1 s."""
        win = self._win
        win.append((t_us, vel_ned, (self.s_ned[0], self.s_ned[1], self.s_ned[2])))
        while len(win) > 2 and t_us - win[1][0] >= _GPS_WINDOW_US:
            win.popleft()
        t0, v0, s0 = win[0]
        dt = (t_us - t0) * 1e-6
        if dt < 0.5 * _GPS_WINDOW_US * 1e-6:
            return
        # Expected integral of R f: E = Delta v - g e3 Delta t; measured: S.
        E = (vel_ned[0] - v0[0], vel_ned[1] - v0[1], vel_ned[2] - v0[2] - g * dt)
        S = (self.s_ned[0] - s0[0], self.s_ned[1] - s0[1], self.s_ned[2] - s0[2])
        nE = math.sqrt(E[0] ** 2 + E[1] ** 2 + E[2] ** 2)
        nS = math.sqrt(S[0] ** 2 + S[1] ** 2 + S[2] ** 2)
        if nE < 1e-6 or nS < 1e-6:
            return
        # delta = S_hat x E_hat rotates the measured integral onto the expected one (tilt only).
        self.delta_ned = (
            (S[1] * E[2] - S[2] * E[1]) / (nS * nE),
            (S[2] * E[0] - S[0] * E[2]) / (nS * nE),
        )
        self.gps_aided_until_us = t_us + _GPS_AID_HOLD_US

    def rotation(self) -> tuple[float, ...]:
        """R_NED_FRD row-major as 9 floats."""
        return quat_to_rot9(self.q)


def quat_to_rot9(q: tuple[float, float, float, float]) -> tuple[float, ...]:
    w, x, y, z = q
    return (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )


class PositionEstimator:
    """NED position, velocity and accelerometer bias (per axis) from accel + GPS / mocap + baro.

    Gains (continuous time): ``k_pos`` pulls the position to a measured one, ``k_vel`` the
    velocity to a measured one, ``k_bias`` learns the accelerometer bias from the velocity
    innovation. With GPS velocity the velocity loop is s^2 + k_vel s + k_bias.
    """

    def __init__(
        self,
        home_lat_deg: float,
        home_lon_deg: float,
        home_alt_m: float,
        g: float,
        gains: tuple[float, float, float] | list[float],
    ) -> None:
        self.home = (home_lat_deg, home_lon_deg, home_alt_m)
        self.g = g
        self.k_pos, self.k_vel, self.k_bias = (float(v) for v in gains)
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.bias = [0.0, 0.0, 0.0]
        self.acc_ned = (0.0, 0.0, 0.0)
        self.have_pos = False
        self.have_baro = False
        self.baro_offset_m = 0.0
        self.last_gps_us = -1
        self.last_baro_us = -1
        self.gps_fix = 0
        self.gps_sats = 0
        self.gps_count = 0
        self.mocap_count = 0

    def predict(self, dt: float, R: tuple[float, ...], f: tuple[float, float, float]) -> None:
        """Integrate a_NED = R f + g e3 - bias over dt."""
        fx, fy, fz = f
        b = self.bias
        ax = R[0] * fx + R[1] * fy + R[2] * fz - b[0]
        ay = R[3] * fx + R[4] * fy + R[5] * fz - b[1]
        az = R[6] * fx + R[7] * fy + R[8] * fz + self.g - b[2]
        self.acc_ned = (ax, ay, az)
        p, v = self.pos, self.vel
        h = 0.5 * dt * dt
        p[0] += v[0] * dt + ax * h
        p[1] += v[1] * dt + ay * h
        p[2] += v[2] * dt + az * h
        v[0] += ax * dt
        v[1] += ay * dt
        v[2] += az * dt

    def _correct_pos(
        self, i: int, meas: float, dt: float, k_pos: float, vel_too: bool = True
    ) -> None:
        e = meas - self.pos[i]
        if not self.have_pos:
            return
        self.pos[i] += min(1.0, k_pos * dt) * e
        if vel_too:
            # Without a velocity measurement the position innovation also drives the velocity
            # (second-order loop with the same bandwidth, critically damped).
            self.vel[i] += min(1.0, 0.25 * k_pos * k_pos * dt) * e

    def _correct_vel(self, i: int, meas: float, dt: float) -> None:
        e = meas - self.vel[i]
        self.vel[i] += min(1.0, self.k_vel * dt) * e
        self.bias[i] -= self.k_bias * dt * e

    def gps(
        self,
        t_us: int,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        vel_ned: tuple[float, float, float] | None,
        fix_type: int,
        sats: int,
    ) -> None:
        self.gps_fix = fix_type
        self.gps_sats = sats
        if fix_type < 3:
            return
        p = geodetic_to_ned(lat_deg, lon_deg, alt_m, *self.home)
        dt = 0.1 if self.last_gps_us < 0 else max(1e-3, (t_us - self.last_gps_us) * 1e-6)
        self.last_gps_us = t_us
        self.gps_count += 1
        if not self.have_pos:
            self.pos = [float(p[0]), float(p[1]), self.pos[2] if self.have_baro else float(p[2])]
            if vel_ned is not None:
                self.vel = list(vel_ned)
            self.have_pos = True
            return
        # GPS position noise (0.2 m) is four times its velocity's integrated over the loop's
        # time constant: a quarter of the gain, and the velocity comes from GPS velocity.
        k_gps = 0.25 * self.k_pos if vel_ned is not None else self.k_pos
        self._correct_pos(0, float(p[0]), dt, k_gps, vel_ned is None)
        self._correct_pos(1, float(p[1]), dt, k_gps, vel_ned is None)
        if vel_ned is not None:
            for i in range(3):
                self._correct_vel(i, vel_ned[i], dt)
        # GPS altitude only re-centres the barometer's offset, slowly (baro is 5x less noisy).
        d_baro = self.pos[2]
        self.baro_offset_m += 0.02 * dt * (float(p[2]) - d_baro)
        if not self.have_baro:
            self._correct_pos(2, float(p[2]), dt, self.k_pos)

    def mocap(self, t_us: int, pos_ned: tuple[float, float, float], dt: float) -> None:
        self.mocap_count += 1
        if not self.have_pos:
            self.pos = list(pos_ned)
            self.have_pos = True
            return
        # Motion capture is precise: a stiffer pull than GPS.
        k = 4.0 * self.k_pos
        for i in range(3):
            self._correct_pos(i, pos_ned[i], dt, k)
        # The velocity innovation of mocap is the position's; it also teaches the bias.
        for i in range(3):
            self.bias[i] -= 0.1 * self.k_bias * dt * (pos_ned[i] - self.pos[i])

    def baro(self, t_us: int, pressure_hpa: float) -> None:
        d = self.home[2] - isa_altitude_m(pressure_hpa * 100.0) + self.baro_offset_m
        dt = 0.02 if self.last_baro_us < 0 else max(1e-3, (t_us - self.last_baro_us) * 1e-6)
        self.last_baro_us = t_us
        if not self.have_baro:
            self.have_baro = True
            self.pos[2] = d
            return
        self._correct_pos(2, d, dt, self.k_pos)

    @property
    def converged(self) -> bool:
        return self.have_pos and self.have_baro and (self.gps_count >= 10 or self.mocap_count >= 10)


class BootCalibration:
    """Gyro bias and accelerometer level offsets from the first second at rest on the ground.

    PX4 calibrates the gyro automatically at boot while the vehicle is still, and its
    accelerometer / level-horizon calibration (done once by the user on a level surface) removes
    the accelerometer's offsets. This does both at boot, assuming the vehicle rests on level
    ground (the plant spawns it on its flat ground plane). Without the accelerometer part a
    turn-on bias of up to 0.196 m/s^2 per axis (PROTOCOLS.md section 1) would tilt the attitude
    estimate by up to 1.6 deg, invisibly in hover.
    """

    def __init__(self, g: float, duration_us: int = 1_000_000, enabled: bool = True) -> None:
        self.g = g
        self.duration_us = duration_us
        self.enabled = enabled
        self.done = not enabled
        self.acc_offset = (0.0, 0.0, 0.0)
        self.gyro_bias = (0.0, 0.0, 0.0)
        self._t0: int | None = None
        self._n = 0
        self._sa = [0.0, 0.0, 0.0]
        self._sg = [0.0, 0.0, 0.0]
        self._sg2 = 0.0

    def add(
        self, t_us: int, acc: tuple[float, float, float], gyro: tuple[float, float, float]
    ) -> bool:
        """Feed one IMU sample; True on the sample that completes the calibration."""
        if self.done:
            return False
        if self._t0 is None:
            self._t0 = t_us
        sa, sg = self._sa, self._sg
        for i in range(3):
            sa[i] += acc[i]
            sg[i] += gyro[i]
        self._sg2 += gyro[0] * gyro[0] + gyro[1] * gyro[1] + gyro[2] * gyro[2]
        self._n += 1
        if t_us - self._t0 < self.duration_us:
            return False
        n = self._n
        ma = [v / n for v in sa]
        mg = [v / n for v in sg]
        var = self._sg2 / n - (mg[0] ** 2 + mg[1] ** 2 + mg[2] ** 2)
        fn = math.sqrt(ma[0] ** 2 + ma[1] ** 2 + ma[2] ** 2)
        # Still and roughly level (within 10 deg): trust it; otherwise keep zero offsets.
        if var < 1e-4 and abs(fn - self.g) < 0.05 * self.g and -ma[2] > 0.98 * fn:
            self.acc_offset = (ma[0], ma[1], ma[2] + self.g)
            self.gyro_bias = (mg[0], mg[1], mg[2])
        self.done = True
        return True

    def track_flight(self, fx: float, fy: float, dt: float) -> None:
        """In free flight the rotors' thrust is the only non-gravity force and it is along body
        z (also with the arm: the rigid vehicle's specific force is T e3 / m_t), so the body
        x / y accelerometer reading (offset-corrected: fx, fy) is what is left of the bias.
        Gated at 0.15 m/s^2, which keeps contact forces above 0.1 N out (pushing, the reading
        is several m/s^2); a 10 s time constant averages arm motion and rotation effects."""
        if fx * fx + fy * fy > _FLIGHT_BIAS_GATE2:
            return
        k = dt / _FLIGHT_BIAS_TAU_S
        o = self.acc_offset
        self.acc_offset = (o[0] + k * fx, o[1] + k * fy, o[2])

    def track(self, acc: tuple[float, float, float], dt: float, tau_s: float = 2.0) -> None:
        """Keep the level offsets current while disarmed on the ground: the accelerometer bias
        random-walks (0.006 m/s^3/sqrt(Hz), PROTOCOLS.md section 1), and every 0.02 m/s^2 of
        horizontal bias is 0.1 deg of tilt (and ~0.2 deg of magnetometer heading) error."""
        fn = math.sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2])
        if abs(fn - self.g) > 0.05 * self.g or -acc[2] < 0.98 * fn:
            return
        k = dt / tau_s
        o = self.acc_offset
        self.acc_offset = (
            o[0] + k * (acc[0] - o[0]),
            o[1] + k * (acc[1] - o[1]),
            o[2] + k * (acc[2] + self.g - o[2]),
        )
