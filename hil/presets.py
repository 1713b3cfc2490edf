"""Plant presets of the seed papers' joints, each with a controller configuration that fits it.

``artisan`` and ``puma``: seed 001 table 2, a torque sensor in series between gearbox and
link (its stiffness is the twist spring k_s), torque feedback by eq. 19 and eq. 11.
``rsea``: seed 002, a 132:1 geared motor driving a 3.49 N m/rad torsional spring through a
Bowden cable (taken as rigid), the spring torque from both encoders, a human subject J_s at the
output, DOB torque mode in zero-torque mode. ``rdht``: seed 003's elbow unit (j = 2), the
second-order unit of eq. 9 (xi = 0.11, w = 25.2 Hz) as a motor inertia on the transmission
spring with the damping to ground that gives eq. 9 exactly, the eq. 3 friction and spring
rate, a cogging table, pressure-sensed torque, the filtered PID of eq. 13, 14. ``rdht2``: seed
003's whole arm (``ARM_PRESETS``), the shoulder and elbow units on two 0.32 m links under the
operational-space law of eq. 19.

Values not in the seeds are marked *assumption* in the comments below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from drive.errors import UsageError
from firmware_py.arm import ArmGeometry, mass_matrix
from firmware_py.config import ControllerConfig
from firmware_py.tomlconf import as_dict, replace
from hil.arm import ArmParams
from hil.params import PlantParams

# seed 003: the elbow's unit. J_m is the water in the two 1 m hoses (5 mm bore) seen at the
# motor through the A_e = 510 mm^2 cylinders on the r = 23.9 mm pulleys (section II):
# 2 rho L A_h (A_e r / A_h)^2 = 1.5e-2 kg m^2, with the rotor's 1e-4 (*assumption*, the AM8043
# class) on top; k_m follows from w^2 = k_m / J_m and the damping from xi = c_m / (2 J_m w)
# (eq. 9). With a lighter J_m the eq. 3 quadratic friction, fed forward from the speed one
# tick late, dominates the unit's inertia and the held-output torque loop limit-cycles.
RDHT_HOSE_BORE_M, RDHT_HOSE_LENGTH_M, RDHT_AREA_M2, RDHT_PULLEY_M = 5e-3, 1.0, 510e-6, 23.9e-3
_HOSE_AREA = math.pi * RDHT_HOSE_BORE_M**2 / 4
RDHT_J_M = 1e-4 + (2 * 1000.0 * RDHT_HOSE_LENGTH_M * _HOSE_AREA
                   * (RDHT_AREA_M2 * RDHT_PULLEY_M / _HOSE_AREA) ** 2)
RDHT_W = 2 * math.pi * 25.2
RDHT_XI = 0.11
RDHT_COGGING = (0.0, 0.012, 0.02, 0.012, 0.0, -0.012, -0.02, -0.012)  # N m, *assumption*


@dataclass(frozen=True)
class Preset:
    """A joint of a seed paper: plant overrides and the controller overrides that fit it."""

    name: str
    seed: str
    plant: dict[str, Any]
    config: dict[str, Any]

    def plant_params(self) -> PlantParams:
        return replace(PlantParams(), self.plant)

    def controller_config(self) -> ControllerConfig:
        return replace(ControllerConfig(), self.config)


def _seed001(name: str, n: float, j_m: float, j_l: float, k_s: float, c_s: float,
             mass: float, com: float, kt: float, fric: dict[str, float],
             controller: dict[str, Any], a_d: float) -> Preset:
    model = {"kt": kt, "j_m": j_m, "ratio": n, "k_s": k_s, "c_s": c_s, "backlash": 0.0,
             "j_l": j_l, "link_mass": mass, "link_com": com}
    return Preset(
        name=name, seed="001",
        plant={"motor": {"j_m": j_m, "kt": kt, "current_limit": 20.0},
               "gearbox": {"fixed_ratio": n, "k_s": k_s, "c_s": c_s, "backlash": 0.0,
                           "friction": fric},
               "link": {"j_l": j_l, "mass": mass, "com": com, "load_encoder": False},
               "torque_sensor": {"present": True, "noise_rms": 0.01},
               "simulation": {"rate_hz": 20000.0}},
        config={"model": model, "limits": {"current": 20.0},
                "loop": {"use_load_encoder": False},
                "observer": {"kind": "lpf_dob"},
                "friction": {"coulomb": fric.get("coulomb", 0.0135),
                             "stiction": fric.get("stiction", 0.018),
                             "viscous": fric.get("viscous", 4.0e-5)},
                "impedance": {"a_d": a_d},
                "collision": {"threshold": 3.0, "speed_gain": 0.5, "accel_gain": 0.3},
                "controller": controller})


PRESETS: dict[str, Preset] = {
    # ARTISAN prototype link: the motor counterbalances the link (mass 0); c_s gives the
    # sensor mode about 4 % damping (*assumption*, the seed neglects damping); kt *assumption*.
    # eq. 19 with K_I = 2 pi 30 Hz (the 30 Hz disturbance-rejection band of section 2.8);
    # 230 Hz is the prototype's measured first resonance (section 2.4).
    "artisan": _seed001("artisan", 6.0, 0.000755, 0.23, 452000.0, 10.0, 0.0, 0.0, 0.1,
                        {}, {"kind": "joint_torque_i", "ki": 2 * math.pi * 30.0,
                             "first_resonance_hz": 230.0}, a_d=0.01),
    # PUMA 560 link 3: the paper's K_p = 19 (f_c about 100 Hz at 500 Hz sampling, section 2.7)
    # is unstable here with the link free (one tick of delay, the hold and the current loop
    # at 1 kHz: the check refuses it); K_p = 5, K_v = 0.015 s, D roll-off 400 Hz give f_c 64 Hz
    # with 7 dB and 24 deg of margin (jointsense analyze --preset puma).
    # Link mass, friction, kt, c_s and the 350 Hz first unmodelled resonance: *assumptions*.
    "puma": _seed001("puma", 53.7, 0.000288, 0.336, 16000.0, 11.5, 1.5, 0.2, 0.26,
                     {"coulomb": 0.05, "stiction": 0.06, "viscous": 1.0e-4},
                     {"kind": "joint_torque_pd", "kp": 5.0, "kv": 0.015,
                      "derivative_filter_hz": 400.0, "first_resonance_hz": 350.0}, a_d=0.05),
    # seed 002: Maxon EC-max 30 on a 132:1 gearbox (kt, current limit *assumptions* from the
    # motor class), motor encoder 1000 counts/rev, subject-side encoder 1250 counts/rev.
    # The spring torque is k (theta_m / N - theta_s): the joint-side pulley angle comes from
    # the motor encoder through the rigid cable. The subject: J_s = 3.3e-3 kg m^2 (the paper's
    # estimate for a macaque forearm; 2e-5 is its critical value), moving +-30 deg at 0.5 Hz
    # through a 1 N m/rad joint (*assumption*).
    "rsea": Preset(
        name="rsea", seed="002",
        plant={"motor": {"j_m": 1.85e-6, "kt": 0.0259, "current_limit": 6.0,
                         "encoder_cpr": 1000, "current_noise_rms": 0.005, "current_lsb": 0.001},
               "gearbox": {"fixed_ratio": 132.0, "k_s": 3.49, "c_s": 0.0, "backlash": 0.0,
                           "friction": {"coulomb": 2.384e-3, "stiction": 1.425e-3,
                                        "viscous": 8.022e-7, "stribeck_speed": 130.75}},
               "link": {"j_l": 1.0e-6, "mass": 0.0, "com": 0.0, "length": 0.25,
                        "load_encoder_cpr": 1250},
               "subject": {"j_s": 3.3e-3, "amplitude_deg": 30.0, "frequency_hz": 0.5,
                           "stiffness": 1.0, "damping": 0.05}},
        config={"model": {"kt": 0.0259, "j_m": 1.85e-6, "ratio": 132.0, "k_s": 3.49,
                          "c_s": 0.0, "backlash": 0.0, "j_l": 3.3e-3, "link_mass": 0.0,
                          "link_com": 0.0, "link_length": 0.25, "motor_cpr": 1000,
                          "load_cpr": 1250},
                "limits": {"current": 6.0, "load_speed": 8.0},
                "trajectory": {"max_speed": 2.0, "max_accel": 20.0},
                "observer": {"kind": "none"}, "friction": {"enabled": False},
                "safety": {"speed_limit": False},
                "controller": {"kind": "dob_torque", "torque_source": "spring",
                               "zero_torque": True}}),
    # seed 003 elbow: direct drive (ratio 1), the eq. 9 unit, eq. 3 friction and spring rate
    # (the elbow's fit), pressure-sensed T_r (noise *assumption*), 20-bit motor encoder;
    # the link (0.32 m, 0.5 kg) is an *assumption*. Target xi_t = sqrt(2)/2, w_t2 = 14 Hz.
    "rdht": Preset(
        name="rdht", seed="003",
        plant={"motor": {"j_m": RDHT_J_M, "kt": 0.5, "current_limit": 20.0,
                         "encoder_cpr": 1 << 20, "cogging_periods": 48,
                         "cogging_table": list(RDHT_COGGING)},
               "gearbox": {"fixed_ratio": 1.0, "k_s": RDHT_J_M * RDHT_W**2, "c_s": 0.0,
                           "backlash": 0.0,
                           "friction": {"coulomb": 0.28, "stiction": 0.28,
                                        "viscous": 2 * RDHT_XI * RDHT_W * RDHT_J_M,
                                        "quadratic": 0.21, "spring_rate": 0.28,
                                        "theta_0": 0.047, "stribeck_speed": 0.05}},
               "link": {"j_l": 0.02, "mass": 0.5, "com": 0.16, "length": 0.32,
                        "load_encoder": False},
               "torque_sensor": {"present": True, "noise_rms": 0.01},
               "simulation": {"rate_hz": 20000.0}},
        config={"model": {"kt": 0.5, "j_m": RDHT_J_M, "ratio": 1.0,
                          "k_s": RDHT_J_M * RDHT_W**2, "c_s": 0.0, "backlash": 0.0,
                          "j_l": 0.02, "link_mass": 0.5, "link_com": 0.16,
                          "link_length": 0.32, "motor_cpr": 1 << 20},
                "limits": {"current": 20.0},
                "loop": {"use_load_encoder": False},
                "observer": {"kind": "lpf_dob"},
                "friction": {"model": "quadratic", "coulomb": 0.28, "viscous": 0.0,
                             "stiction": 0.0, "quadratic": 0.21, "spring_rate": 0.28,
                             "theta_0": 0.047, "dead_zone": 1.0},
                "impedance": {"a_d": 0.05},
                "collision": {"threshold": 1.0, "hysteresis": 0.3, "speed_gain": 0.2,
                              "accel_gain": 0.05},
                "controller": {"kind": "filtered_pid", "xi": RDHT_XI, "omega_hz": 25.2,
                               "xi_t": math.sqrt(2) / 2, "omega_t_hz": 14.0}}),
}


# seed 003 arm (section II, fig. 4): links 0.32 m; joints of 700 g incl. two pressure sensors;
# joint encoders 4096 cpr; motors with 20-bit encoders. Link masses, centres and inertias are
# *assumptions*: link 1 a 0.3 kg tube carrying the 0.7 kg elbow joint at its tip, link 2 a
# 0.3 kg tube with a 0.2 kg handle at its tip (the shoulder joint sits at the base).
RDHT2_GEO = ArmGeometry(l1=0.32, l2=0.32, m1=1.0, c1=0.272, i1=0.0085, m2=0.5, c2=0.224,
                        i2=0.0056)
# shoulder unit (j = 1): xi1 = 0.15, w1 = 29.7 Hz; J_m and k_t are *assumptions* (J_m 2e-3,
# below the elbow's hose-water 1.5e-2: the arm's gains and its ISO supervision were tuned on
# it); the elbow (j = 2) is the rdht preset's unit. Both use the elbow's eq. 3 fit
# ("similar results are obtained at the shoulder joint": the same modular transmission).
RDHT2_UNITS = ((2.0e-3, 2 * math.pi * 29.7, 0.15, 1.0), (RDHT_J_M, RDHT_W, RDHT_XI, 0.5))
RDHT2_TARGET_HZ = (16.0, 14.0)  # w_t1, w_t2 of the filtered PIDs (seed 003 fig. 4)
RDHT2_LIMITS_DEG = ((-50.0, 90.0), (-5.0, 135.0))  # 140 deg of travel each (section II)


def _rdht2_unit(j: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Plant and axis tables of joint j of the arm (0 shoulder, 1 elbow)."""
    j_m, w, xi, kt = RDHT2_UNITS[j]
    k_m = j_m * w * w  # eq. 9: w^2 = k_m / J_m, xi = c_m / (2 J_m w)
    fric = {"coulomb": 0.28, "stiction": 0.28, "viscous": 2 * xi * w * j_m, "quadratic": 0.21,
            "spring_rate": 0.28, "theta_0": 0.047, "stribeck_speed": 0.05}
    plant = {"motor": {"j_m": j_m, "kt": kt, "current_limit": 20.0, "encoder_cpr": 1 << 20,
                       "cogging_periods": 48, "cogging_table": list(RDHT_COGGING)},
             "gearbox": {"fixed_ratio": 1.0, "k_s": k_m, "c_s": 0.0, "backlash": 0.0,
                         "friction": fric},
             "link": {"load_encoder": True, "load_encoder_cpr": 4096},
             "torque_sensor": {"present": True, "noise_rms": 0.01},
             "simulation": {"rate_hz": 10000.0, "seed": 1 + j}}
    # the observer's rigid joint: the arm's diagonal inertia at a right-angled elbow
    j_l = mass_matrix(RDHT2_GEO, (0.0, 0.5 * math.pi))[j][j]
    g = RDHT2_GEO
    mass = g.m1 + g.m2 if j == 0 else g.m2
    com = (g.m1 * g.c1 + g.m2 * (g.l1 + g.c2)) / mass if j == 0 else g.c2
    lo, hi = RDHT2_LIMITS_DEG[j]
    axis = {"name": ("shoulder", "elbow")[j], "node": 1 + j,
            "model": {"kt": kt, "j_m": j_m, "ratio": 1.0, "k_s": k_m, "c_s": 0.0,
                      "backlash": 0.0, "j_l": j_l, "link_mass": mass, "link_com": com,
                      "link_length": g.l1 + g.l2 if j == 0 else g.l2,
                      "motor_cpr": 1 << 20, "load_cpr": 4096},
            "limits": {"current": 20.0, "position_min_deg": lo, "position_max_deg": hi},
            "safety": {"contact_radius": g.l1 + g.l2 if j == 0 else g.l2},
            "controller": {"kind": "filtered_pid", "xi": xi, "omega_hz": w / (2 * math.pi),
                           "xi_t": math.sqrt(2) / 2, "omega_t_hz": RDHT2_TARGET_HZ[j]}}
    return plant, axis


@dataclass(frozen=True)
class ArmPreset:
    """A seed paper's arm: the plant (both units and the links) and the system configuration
    mapping (``[[axis]]`` tables, ``[controller] kind = "opspace"``, ``[opspace]``)."""

    name: str
    seed: str
    joints: tuple[dict[str, Any], dict[str, Any]]
    geometry: ArmGeometry
    initial_deg: tuple[float, float]
    config: dict[str, Any]

    def arm_params(self, overrides: dict[str, Any] | None = None) -> ArmParams:
        """The plant, with ``overrides`` (e.g. a scenario's contact and push tables)."""
        base = ArmParams(joints=(replace(PlantParams(), self.joints[0]),
                                 replace(PlantParams(), self.joints[1])),
                         geometry=self.geometry, initial_deg=self.initial_deg)
        return replace(base, overrides) if overrides else base


def _rdht2() -> ArmPreset:
    (p1, a1), (p2, a2) = _rdht2_unit(0), _rdht2_unit(1)
    # the loop runs at 1 kHz (the seed's 2 kHz: see the README's bus budget). K_e, D_e, k_f
    # and the observers' 5 Hz are *assumptions* (the seed's stiffness test used diag(160, 80)
    # N/m). theta' comes from the motor angles: with the joint encoders (the seed's eq. 21)
    # the torque loops' 14 to 16 Hz lag lets D_e feed the units' transmission mode and D_e
    # above about 5 N s/m is unstable in the light direction of the end effector (about
    # 0.3 kg); from the motors D_e = 15 holds, and K_e = 200 does not at every pose
    # (tests/test_arm.py). The rigid-joint observer sees the units' 30 Hz mode through the motor
    # speed, hence 5 Hz. The feedforward keeps eq. 3's c_u and c_e; c_v |w| w, fitted on 0.1
    # to 3 rad/s strokes, fed forward a tick late on the 30 Hz mode, sustains a 5 N m limit
    # cycle at (-20, 110) deg: the PIDs' integrators take it. The Cartesian reference: in the
    # heavy direction (1.3 to 3.2 kg over the workspace) K_e and D_e are a 6 to 10 rad/s loop
    # with zeta 0.4 to 0.6, so a reference reaching its top speed in 0.13 s (1 m/s^2) makes
    # the arm overshoot it; 0.3 m/s^2 takes 2 to 3 of its time constants. Below the
    # feedforward's 1 rad/s dead zone the units' torque loops stick and surge: the arm peaked
    # at 1.25 x its reference speed (tests/test_arm.py, the seeded steps), hence a top speed of
    # 0.8 of the ISO limit (*assumptions*, both).
    config = {"controller": {"kind": "opspace"},
              "loop": {"use_load_encoder": True},
              "observer": {"kind": "lpf_dob", "bandwidth_hz": 5.0},
              "friction": {"model": "quadratic", "coulomb": 0.28, "viscous": 0.0,
                           "stiction": 0.0, "quadratic": 0.0, "spring_rate": 0.28,
                           "theta_0": 0.047, "dead_zone": 1.0},
              "collision": {"threshold": 2.0, "hysteresis": 0.5, "speed_gain": 0.2,
                            "accel_gain": 0.05, "reaction": "stop_hold"},
              "safety": {"regions": ["hand_fingers"]},
              "opspace": {"k_e": [[120.0, 0.0], [0.0, 120.0]],
                          "d_e": [[15.0, 0.0], [0.0, 15.0]],
                          "dls_damping": 0.01, "speed_filter": 200.0, "speed_source": "motor",
                          "max_accel": 0.3, "speed_fraction": 0.8,
                          "geometry": as_dict(RDHT2_GEO)},
              "axis": [a1, a2]}
    return ArmPreset(name="rdht2", seed="003", joints=(p1, p2), geometry=RDHT2_GEO,
                     initial_deg=(30.0, 60.0), config=config)


ARM_PRESETS: dict[str, ArmPreset] = {"rdht2": _rdht2()}


def arm_preset(name: str) -> ArmPreset:
    """The arm preset ``name``, or a UsageError naming the ones there are."""
    if name not in ARM_PRESETS:
        raise UsageError(f"no arm preset '{name}' (one of: {', '.join(ARM_PRESETS)})")
    return ARM_PRESETS[name]


def preset(name: str) -> Preset:
    """The preset ``name``, or a UsageError naming the ones there are."""
    if name not in PRESETS:
        raise UsageError(f"no preset '{name}' (one of: {', '.join(PRESETS)})")
    return PRESETS[name]
