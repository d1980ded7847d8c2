//! Quadrotor path tracking: the Newton–Euler model of Luukkonen, "Modelling and control
//! of quadcopter" (Aalto University, 2011), following a reference point that flies along
//! +x at constant speed and altitude.
//!
//! Frames: the inertial frame has z up (gravity −g·e_z); the body frame has x along the
//! arm of rotor 1, y along the arm of rotor 2, z along the thrust. The attitude is the
//! Euler angles η = (φ, θ, ψ), roll, pitch, yaw, in Luukkonen's ZYX order: R = R_z(ψ)
//! R_y(θ) R_x(φ) maps body to inertial coordinates, so the thrust points along
//! R·e_z = (cψ sθ cφ + sψ sφ, sψ sθ cφ − cψ sφ, cθ cφ): a positive pitch tilts it
//! towards +x, a positive roll towards −y (at ψ = 0). The angular velocity is carried as
//! the body rates ν = (p, q, r), Luukkonen's Newton–Euler form (his §2.1):
//!
//!   m·ξ̈ = −m·g·e_z + R·(0, 0, T) − A·ξ̇,        T = k·Σ Ω_i²,
//!   η̇ = W_η⁻¹·ν,  W_η = [[1, 0, −sθ], [0, cφ, cθ sφ], [0, −sφ, cθ cφ]],
//!   I·ν̇ = τ − ν × (I·ν),                      I = diag(Ixx, Iyy, Izz),
//!
//! with m = 0.468 kg, arm l = 0.225 m, thrust factor k = 2.980e-6 N s², drag torque
//! factor b = 1.140e-7 N m s², Ixx = Iyy = 4.856e-3 kg m², Izz = 8.801e-3 kg m², linear
//! drag A = diag(0.25, 0.25, 0.25) kg/s and g = 9.81 m/s². The rotors' inertia is
//! neglected: Luukkonen's gyroscopic term Γ (I_r·(ν × e_z)·Ω_Γ) is dropped, so the rotor
//! speeds act only through thrust and drag torque.
//!
//! Rotors and signs: rotor 1 sits on the body's +x arm, 2 on +y, 3 on −x, 4 on −y
//! (counter-clockwise seen from above); rotors 1 and 3 spin clockwise seen from above,
//! 2 and 4 counter-clockwise, so each rotor's drag torque turns the body the other way:
//!
//!   τ_φ = l·k·(Ω2² − Ω4²),  τ_θ = l·k·(Ω3² − Ω1²),  τ_ψ = b·(Ω1² − Ω2² + Ω3² − Ω4²).
//!
//! τ_θ and τ_ψ are Luukkonen's; his printed τ_φ = l·k·(−Ω2² + Ω4²) is the thrusts'
//! moment about +x only with rotor 2 on the −y arm, so with this numbering its sign is
//! flipped (the tests check all three against Σ r_i × F_i and the spins). So: speeding
//! up rotor 2 and slowing 4 rolls +φ and the body then accelerates towards −y; speeding
//! up 3 and slowing 1 pitches +θ and accelerates towards +x; speeding up 1 and 3 and
//! slowing 2 and 4 yaws +ψ (counter-clockwise seen from above).
//!
//! Inputs: four actions a_i ∈ [−1, 1] (clipped), the rotor speeds as offsets around hover,
//! Ω_i = Ω_h + a_i·ΔΩ with Ω_h = √(m·g / (4k)) ≈ 620.6 rad/s and ΔΩ = 200 rad/s, so
//! Ω_i ∈ [420.6, 820.6] rad/s: at most 1.75 times the hover thrust, at least 0.46 times.
//!
//! The task: a reference point flies along +x at v_ref = 1 m/s at altitude z_ref = 2 m
//! (over y = 0). The state is in error coordinates, which makes its dynamics
//! time-invariant (the reference's velocity is constant, so t appears nowhere):
//!
//!   [e_x, e_y, e_z, e_vx, e_vy, e_vz, φ, θ, ψ, p, q, r],
//!
//! e = ξ − ξ_ref(t) (m), e_v = ξ̇ − (v_ref, 0, 0) (m/s), angles in rad, body rates in
//! rad/s. The altitude is z = z_ref + e_z (the ground is at z = 0).
//!
//! Key decisions:
//! - Body rates rather than Euler-angle rates: Luukkonen's Euler–Lagrange form (§2.2)
//!   η̈ = J⁻¹(τ_B − C(η, η̇)·η̇), J = W_ηᵀ·I·W_η, takes the body torque τ_B as the Euler
//!   angles' generalised torque, which is W_ηᵀ·τ_B, so the two forms agree only to first
//!   order about level flight. The Newton–Euler form needs no C(η, η̇), is exact, and
//!   its rates are what a gyroscope measures.
//! - One classic RK4 step of dt = 0.02 s with the rotor speeds held over it. φ and θ are
//!   kept as they are (the flight ends once |φ| or |θ| exceeds 1.2 rad, well short of
//!   W_η's singularity at |θ| = π/2); ψ is wrapped to (−π, π] after each step.
//! - Flying at v_ref against the linear drag needs a constant forward tilt: zero tracking
//!   error is held at the trim pitch θ* = atan(A_x·v_ref / (m·g)) ≈ 0.0544 rad, with all
//!   four rotors at Ω* = √(√((m·g)² + (A_x·v_ref)²) / (4k)) ≈ 621.1 rad/s (action
//!   a* ≈ 0.0023). That state is the spec's equilibrium; [`Quadrotor::trim_action`] is
//!   the action that holds it.
//! - The observation encodes ψ as (sin ψ, cos ψ), continuous across the wrap, so the
//!   observation is a 1-Lipschitz function of the state on the ψ circle.
//! - No interval extension: the quadrotor is certified by sampling.

use crate::{Env, EnvSpec};
use rand::{Rng, RngCore};
use std::f64::consts::PI;

/// Mass m, kg.
pub const MASS: f64 = 0.468;
/// Gravitational acceleration g, m/s².
pub const GRAVITY: f64 = 9.81;
/// Distance l from the centre of mass to each rotor, m.
pub const ARM: f64 = 0.225;
/// Thrust factor k: a rotor at Ω rad/s lifts k·Ω² N (k in N s²).
pub const THRUST_FACTOR: f64 = 2.980e-6;
/// Drag torque factor b: a rotor at Ω rad/s turns the body with b·Ω² N m (b in N m s²).
pub const DRAG_TORQUE_FACTOR: f64 = 1.140e-7;
/// Principal moments of inertia (Ixx, Iyy, Izz), kg m².
pub const INERTIA: [f64; 3] = [4.856e-3, 4.856e-3, 8.801e-3];
/// Linear drag coefficients (A_x, A_y, A_z), kg/s: the drag force is −A·ξ̇.
pub const LINEAR_DRAG: [f64; 3] = [0.25, 0.25, 0.25];
/// Rotor-speed range ΔΩ per unit action, rad/s: Ω_i = Ω_h + a_i·ΔΩ.
pub const ROTOR_SPEED_RANGE: f64 = 200.0;
/// Simulation step, s.
pub const DT: f64 = 0.02;
/// 10 s episodes.
pub const MAX_EPISODE_STEPS: u32 = 500;
/// Speed of the reference point along +x, m/s.
pub const REFERENCE_SPEED: f64 = 1.0;
/// Altitude of the reference point, m. Far enough above the ground that the reset's
/// altitude errors (±1 m) and the domain's (±1.5 m) start in the air.
pub const REFERENCE_ALTITUDE: f64 = 2.0;
/// The flight ends when a position error exceeds this, m (the reference is lost).
pub const POSITION_LIMIT: f64 = 5.0;
/// The flight ends when |φ| or |θ| exceeds this, rad (the quadrotor is flipping over).
pub const TILT_LIMIT: f64 = 1.2;
/// The flight ends when a body rate exceeds this, rad/s: a spin this fast is a lost
/// controller (and beyond what one RK4 step of 0.02 s resolves well).
pub const RATE_LIMIT: f64 = 15.0;

/// The tracking test: the distance to the reference point falls below 0.1 m …
pub const POSITION_TOLERANCE: f64 = 0.1;
/// … and stays below it for the last 2 s of the 10 s flight.
pub const SETTLED_STEPS: u32 = 100;

/// Reward per second of cost: r = −COST_RATE·c̃·dt (see [`tracking_cost`]), the car's
/// rate, so that returns read alike and a change of dt would not change what a return
/// means.
const COST_RATE: f64 = 20.0;

/// The bound C of the per-step cost: c̃ = C·c/(C + c) < C saturates the tracking cost c,
/// which is ≈ c near the reference (c̃ = 0.995·c at ‖e‖ = 0.1 m) and grows ever more
/// slowly far from it (c̃ = 1 at ‖e‖ = 1.4 m at rest, 1.3 at 2 m, 1.85 at the 5 m limit).
/// A bounded cost is what lets a finite [`CRASH_PENALTY`] cover any rest of the flight.
pub const COST_CAP: f64 = 2.0;

/// Extra cost of the step that crashes or diverges (see [`Quadrotor`]'s termination): the
/// episode ends there without bootstrap, so without a price on it a policy could save
/// the rest of the episode's cost by crashing. The price is the most the whole episode
/// could cost in the air, COST_RATE·dt·[`COST_CAP`] on each of its 500 steps (= 400):
/// every step in the air costs less than COST_RATE·dt·C, so crashing at any step costs
/// more than any way of flying on to the time limit, however far off. (With the
/// unbounded cost and a fixed price of 200, a policy flying 2 m off paid 1.6 per step,
/// 800 over the episode, and crashing early was the better deal.)
pub const CRASH_PENALTY: f64 = COST_RATE * DT * COST_CAP * MAX_EPISODE_STEPS as f64;

/// Reset half-widths around the equilibrium: position errors ±1 m, velocity errors
/// ±0.5 m/s, angles ±0.2 rad, body rates ±0.2 rad/s.
const RESET: [f64; 4] = [1.0, 0.5, 0.2, 0.2];
/// Certification domain half-widths around the equilibrium, of the same kind as the
/// reset's with a margin: position errors ±1.5 m, velocity errors ±1 m/s, roll and
/// pitch ±0.5 rad, body rates ±1 rad/s; ψ spans the whole circle.
const DOMAIN: [f64; 4] = [1.5, 1.0, 0.5, 1.0];

/// Mean return at which the tracking task counts as solved. The tests' cascaded PD
/// controller averages −9.9 over 100 resets (worst −19.4). −15 leaves a learned policy
/// room, while the same controller with half the outer loop's bandwidth (1 rad/s) falls
/// short at −19.3; without its drag feed-forward (a steady 0.13 m lag behind the
/// reference, which fails the tracking test) it still clears it at −13.7. (With the
/// unsaturated cost these were −13.7, −26.5 and −17.7, and the threshold −20.)
const SOLVED_RETURN: f64 = -15.0;

/// Indices of the state vector.
const EX: usize = 0;
const EV: usize = 3;
const PHI: usize = 6;
const THETA: usize = 7;
const PSI: usize = 8;
const RATES: usize = 9;

/// Ω_h = √(m·g / (4k)), the rotor speed at which four rotors lift the weight, rad/s.
pub fn hover_rotor_speed() -> f64 {
    (MASS * GRAVITY / (4.0 * THRUST_FACTOR)).sqrt()
}

/// Wraps an angle to (−π, π], leaving angles already there untouched.
fn wrap_angle(x: f64) -> f64 {
    if x > -PI && x <= PI {
        return x;
    }
    let w = x.rem_euclid(2.0 * PI);
    if w > PI {
        w - 2.0 * PI
    } else {
        w
    }
}

/// Body torques (τ_φ, τ_θ, τ_ψ), N m, of rotors turning at `omega` rad/s (see the module
/// doc for the numbering and spin directions).
pub fn rotor_torques(omega: [f64; 4]) -> [f64; 3] {
    let sq = omega.map(|w| w * w);
    [
        ARM * THRUST_FACTOR * (sq[1] - sq[3]),
        ARM * THRUST_FACTOR * (sq[2] - sq[0]),
        DRAG_TORQUE_FACTOR * (sq[0] - sq[1] + sq[2] - sq[3]),
    ]
}

/// The state's time derivative with the rotors at `omega` rad/s, for a reference flying
/// at `v_ref` m/s along +x (see the module doc).
fn derivative(s: &[f64; 12], omega: [f64; 4], v_ref: f64) -> [f64; 12] {
    let thrust = THRUST_FACTOR * omega.iter().map(|w| w * w).sum::<f64>();
    let torque = rotor_torques(omega);
    let (sphi, cphi) = s[PHI].sin_cos();
    let (sth, cth) = s[THETA].sin_cos();
    let (spsi, cpsi) = s[PSI].sin_cos();
    let velocity = [s[EV] + v_ref, s[EV + 1], s[EV + 2]];
    // R·e_z, the thrust's direction in the inertial frame.
    let up = [
        cpsi * sth * cphi + spsi * sphi,
        spsi * sth * cphi - cpsi * sphi,
        cth * cphi,
    ];
    let [p, q, r] = [s[RATES], s[RATES + 1], s[RATES + 2]];
    let [ixx, iyy, izz] = INERTIA;
    // η̇ = W_η⁻¹·ν.
    let tilt = q * sphi + r * cphi;
    let mut d = [0.0; 12];
    for i in 0..3 {
        // ė = e_v: the reference's velocity is constant.
        d[EX + i] = s[EV + i];
        d[EV + i] = (thrust * up[i] - LINEAR_DRAG[i] * velocity[i]) / MASS;
    }
    d[EV + 2] -= GRAVITY;
    d[PHI] = p + tilt * sth / cth;
    d[THETA] = q * cphi - r * sphi;
    d[PSI] = tilt / cth;
    // I·ν̇ = τ − ν × (I·ν).
    d[RATES] = (torque[0] + (iyy - izz) * q * r) / ixx;
    d[RATES + 1] = (torque[1] + (izz - ixx) * r * p) / iyy;
    d[RATES + 2] = (torque[2] + (ixx - iyy) * p * q) / izz;
    d
}

/// One classic RK4 step of `h` seconds with the rotors held at `omega`; ψ unwrapped.
fn rk4(s: &[f64; 12], omega: [f64; 4], v_ref: f64, h: f64) -> [f64; 12] {
    let shifted = |k: &[f64; 12], c: f64| -> [f64; 12] { std::array::from_fn(|i| s[i] + c * k[i]) };
    let k1 = derivative(s, omega, v_ref);
    let k2 = derivative(&shifted(&k1, 0.5 * h), omega, v_ref);
    let k3 = derivative(&shifted(&k2, 0.5 * h), omega, v_ref);
    let k4 = derivative(&shifted(&k3, h), omega, v_ref);
    std::array::from_fn(|i| s[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

/// The action as applied: clipped to [−1, 1]. A NaN passes through and ends the flight
/// (a NaN state is terminal), as the car's does.
fn clipped(action: &[f32]) -> [f64; 4] {
    std::array::from_fn(|i| (action[i] as f64).clamp(-1.0, 1.0))
}

/// c̃ = C·c/(C + c) with c = ‖e‖² + 0.1·‖e_v‖² + 0.01·‖a − a*‖², before the step: the
/// tracking errors (a velocity error of 1 m/s weighs like 0.3 m of position error) and a
/// small cost on the rotor speeds' departure from the trim a*, so that holding the
/// equilibrium costs nothing and the controller does not chatter, saturated below
/// C = [`COST_CAP`]. Attitude and rates are not priced: how the quadrotor tilts to track
/// is its business, and stability is not in the reward.
fn tracking_cost(s: &[f64], a: &[f64; 4], trim: f64) -> f64 {
    let pos: f64 = s[EX..EX + 3].iter().map(|e| e * e).sum();
    let vel: f64 = s[EV..EV + 3].iter().map(|e| e * e).sum();
    let act: f64 = a.iter().map(|a| (a - trim) * (a - trim)).sum();
    let c = pos + 0.1 * vel + 0.01 * act;
    // A NaN state gives a NaN cost, as before: the flight ends on it anyway.
    COST_CAP * c / (COST_CAP + c)
}

/// Crashed or diverged: a position error beyond ±5 m, below the ground (z < 0), |φ| or
/// |θ| beyond 1.2 rad, or a body rate beyond 15 rad/s; anything non-finite counts.
fn failed(s: &[f64]) -> bool {
    let inside = s[EX..EX + 3].iter().all(|e| e.abs() <= POSITION_LIMIT)
        && s[EX + 2] >= -REFERENCE_ALTITUDE
        && s[EV..EV + 3].iter().all(|v| v.is_finite())
        && s[PHI].abs() <= TILT_LIMIT
        && s[THETA].abs() <= TILT_LIMIT
        && s[PSI].is_finite()
        && s[RATES..RATES + 3].iter().all(|w| w.abs() <= RATE_LIMIT);
    !inside
}

/// The trim of steady flight at the reference speed: pitch θ* (rad), rotor speed Ω*
/// (rad/s, all four) and the action a* that gives it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trim {
    pub pitch: f64,
    pub rotor_speed: f64,
    pub action: f64,
}

impl Trim {
    /// Drag A_x·v_ref is balanced by the thrust's forward part T·sin θ*, weight by its
    /// vertical part T·cos θ* (no roll, no yaw, no other velocity).
    fn at_speed(v_ref: f64) -> Trim {
        let (drag, weight) = (LINEAR_DRAG[0] * v_ref, MASS * GRAVITY);
        let thrust = drag.hypot(weight);
        let rotor_speed = (thrust / (4.0 * THRUST_FACTOR)).sqrt();
        Trim {
            pitch: drag.atan2(weight),
            rotor_speed,
            action: (rotor_speed - hover_rotor_speed()) / ROTOR_SPEED_RANGE,
        }
    }
}

/// The quadrotor tracking a reference that flies along +x at `v_ref` m/s at 2 m altitude
/// (see the module doc for the model, the state and the rotors).
///
/// Observation (13 f32): `[e_x, e_y, e_z, e_vx, e_vy, e_vz, φ, θ, sin ψ, cos ψ, p, q, r]`,
/// the tracking errors in the inertial frame, the attitude and the body rates. Actions
/// (4): the rotor-speed offsets a_i ∈ [−1, 1], Ω_i = Ω_h + a_i·200 rad/s.
///
/// Reward −20·c̃·dt with c̃ = 2c/(2 + c), c = ‖e‖² + 0.1·‖e_v‖² + 0.01·‖a − a*‖² (before
/// the step), so each step costs less than 0.8, minus [`CRASH_PENALTY`] (400, the most
/// 500 steps in the air could cost) on the step that ends the flight. Episodes end (no bootstrap) when a
/// position error exceeds 5 m, the altitude drops below 0 (e_z < −2 m), |φ| or |θ|
/// exceeds 1.2 rad or a body rate 15 rad/s, and are truncated after 500 steps (10 s).
///
/// Reset: uniform around the equilibrium, position errors ±1 m, velocity errors
/// ±0.5 m/s, φ, θ − θ*, ψ within ±0.2 rad, body rates ±0.2 rad/s. Domain: the same kind
/// of box, ±1.5 m, ±1 m/s, φ, θ − θ* within ±0.5 rad, body rates ±1 rad/s, and ψ the
/// whole circle (−π, π], the only periodic coordinate. No face is invariant.
///
/// The equilibrium is zero tracking error at the trim attitude (0, θ*, 0) with zero
/// rates, held by the action a* on all four rotors ([`Quadrotor::trim_action`]).
#[derive(Clone, Debug)]
pub struct Quadrotor {
    spec: EnvSpec,
    v_ref: f64,
    trim: Trim,
}

impl Quadrotor {
    /// The task with the reference at `v_ref` m/s (0 is hovering at a fixed point),
    /// registered as `id`.
    pub fn new(id: &'static str, v_ref: f64) -> Self {
        assert!(v_ref.is_finite(), "reference speed {v_ref}");
        let trim = Trim::at_speed(v_ref);
        let mut equilibrium = vec![0.0; 12];
        equilibrium[THETA] = trim.pitch;
        let [pos, vel, tilt, rate] = DOMAIN;
        let around = |k: usize, h: f64| (equilibrium[k] - h, equilibrium[k] + h);
        let mut domain: Vec<(f64, f64)> = (0..12)
            .map(|k| match k {
                0..=2 => around(k, pos),
                3..=5 => around(k, vel),
                6 | 7 => around(k, tilt),
                _ => around(k, rate),
            })
            .collect();
        domain[PSI] = (-PI, PI);
        Self {
            spec: EnvSpec {
                id,
                obs_dim: 13,
                act_dim: 4,
                state_dim: 12,
                action_low: vec![-1.0; 4],
                action_high: vec![1.0; 4],
                dt: DT,
                max_episode_steps: MAX_EPISODE_STEPS,
                state_names: vec![
                    "e_x", "e_y", "e_z", "e_vx", "e_vy", "e_vz", "phi", "theta", "psi", "p", "q",
                    "r",
                ],
                action_names: vec!["rotor1", "rotor2", "rotor3", "rotor4"],
                domain,
                periodic: (0..12).map(|k| k == PSI).collect(),
                // Nothing is clipped: every face can be crossed.
                invariant: vec![false; 12],
                // The identity on eleven coordinates and ψ ↦ (sin ψ, cos ψ), whose
                // Jacobian has norm 1 (and chord ≤ arc across the wrap).
                observation_lipschitz: 1.0,
                equilibrium,
                solved_return: SOLVED_RETURN,
            },
            v_ref,
            trim,
        }
    }

    /// The registered task, "quadrotor": the reference at 1 m/s.
    pub fn tracking() -> Self {
        Self::new("quadrotor", REFERENCE_SPEED)
    }

    /// The reference speed v_ref, m/s.
    pub fn reference_speed(&self) -> f64 {
        self.v_ref
    }

    /// The trim of steady flight at v_ref (θ*, Ω*, a*).
    pub fn trim(&self) -> Trim {
        self.trim
    }

    /// The action that holds the equilibrium: a* on all four rotors.
    pub fn trim_action(&self) -> [f32; 4] {
        [self.trim.action as f32; 4]
    }

    /// The rotor speeds, rad/s, an action commands (clipped).
    pub fn rotor_speeds(action: &[f32]) -> [f64; 4] {
        clipped(action).map(|a| hover_rotor_speed() + a * ROTOR_SPEED_RANGE)
    }

    /// One step with the rotors held at `omega` rad/s (no clipping), ψ wrapped after.
    fn advance(&self, state: &mut [f64], omega: [f64; 4], h: f64) {
        let s: &[f64; 12] = (&state[..12]).try_into().expect("12 states");
        let mut next = rk4(s, omega, self.v_ref, h);
        next[PSI] = wrap_angle(next[PSI]);
        state[..12].copy_from_slice(&next);
    }
}

impl Env for Quadrotor {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn sound_infeasible_because(&self) -> Option<String> {
        Some(
            "the 12-state step has no interval extension here (a paving of 12 dimensions at a useful resolution is out of reach), and no 2-D slice through the equilibrium can stand in for it: no 2-D subspace is invariant under a learned policy, so a slice's closed loop would be a different system from the one flown"
                .into(),
        )
    }

    fn reset(&self, rng: &mut dyn RngCore, state: &mut [f64]) {
        let [pos, vel, angle, rate] = RESET;
        for (k, x) in state.iter_mut().enumerate().take(12) {
            let h = match k {
                0..=2 => pos,
                3..=5 => vel,
                6..=8 => angle,
                _ => rate,
            };
            *x = self.spec.equilibrium[k] + rng.gen_range(-h..h);
        }
    }

    fn observe(&self, state: &[f64], obs: &mut [f32]) {
        for k in 0..8 {
            obs[k] = state[k] as f32;
        }
        let (s, c) = state[PSI].sin_cos();
        obs[8] = s as f32;
        obs[9] = c as f32;
        for k in 0..3 {
            obs[10 + k] = state[RATES + k] as f32;
        }
    }

    fn step(&self, state: &mut [f64], action: &[f32]) -> f64 {
        let a = clipped(action);
        let reward = -COST_RATE * tracking_cost(state, &a, self.trim.action) * DT;
        self.advance(
            state,
            a.map(|a| hover_rotor_speed() + a * ROTOR_SPEED_RANGE),
            DT,
        );
        if failed(state) {
            reward - CRASH_PENALTY
        } else {
            reward
        }
    }

    fn terminated(&self, state: &[f64]) -> bool {
        failed(state)
    }

    fn canonicalize(&self, state: &mut [f64]) {
        state[PSI] = wrap_angle(state[PSI]);
    }

    /// ‖e‖, the distance to the reference point, and ‖e_v‖.
    fn tracking_errors(&self, state: &[f64], out: &mut [f64]) {
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        out[0] = norm(&state[EX..EX + 3]);
        out[1] = norm(&state[EV..EV + 3]);
    }

    /// The flight seen from the side: the world position's x (the reference point is at
    /// v_ref·t) and altitude z, after `step` steps of an episode.
    fn world_xy_at(&self, state: &[f64], step: u32) -> Option<(f64, f64)> {
        let t = step as f64 * DT;
        Some((
            self.v_ref * t + state[EX],
            REFERENCE_ALTITUDE + state[EX + 2],
        ))
    }

    /// The reference point's path over a 10 s episode, in the same x–z plane.
    fn reference_xy(&self) -> Vec<(f64, f64)> {
        let end = self.v_ref * MAX_EPISODE_STEPS as f64 * DT;
        vec![(0.0, REFERENCE_ALTITUDE), (end, REFERENCE_ALTITUDE)]
    }

    /// x against altitude, each fitted to the flights (altitude errors of centimetres
    /// would vanish at the scale of the 10 m flown).
    fn world_frame(&self) -> crate::WorldFrame {
        crate::WorldFrame {
            axes: ["x (m)", "altitude z (m)"],
            equal_scale: false,
        }
    }

    fn tracking(&self) -> Option<crate::Tracking> {
        Some(crate::Tracking {
            names: vec!["position_error_m", "velocity_error_m_s"],
            index: 0,
            tolerance: POSITION_TOLERANCE,
            test: crate::TrackingTest::SettlesWithin {
                hold_steps: SETTLED_STEPS,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    const HOVER: [f32; 4] = [0.0; 4];

    fn hovering() -> Quadrotor {
        Quadrotor::new("quadrotor-hover", 0.0)
    }

    fn max_abs(s: &[f64]) -> f64 {
        s.iter().fold(0.0, |m, x| m.max(x.abs()))
    }

    #[test]
    fn hover_speed_and_trim_are_the_stated_numbers() {
        assert!(
            (hover_rotor_speed() - 620.6).abs() < 0.05,
            "{}",
            hover_rotor_speed()
        );
        let trim = Quadrotor::tracking().trim();
        // tan θ* = A_x·v_ref / (m·g) = 0.25 / 4.591.
        assert!((trim.pitch.tan() - 0.25 / (MASS * GRAVITY)).abs() < 1e-15);
        assert!((trim.pitch - 0.0544).abs() < 1e-4, "{trim:?}");
        assert!((trim.rotor_speed - 621.07).abs() < 0.01, "{trim:?}");
        assert!((trim.action - 0.0023).abs() < 1e-4, "{trim:?}");
        assert_eq!(hovering().trim().action, 0.0);
    }

    /// At Ω_h on all rotors, level, at rest, hovering at the reference: nothing moves.
    #[test]
    fn hover_holds_still() {
        let env = hovering();
        let mut x = [0.0; 12];
        for k in 0..250 {
            let r = env.step(&mut x, &HOVER);
            assert!(max_abs(&x) < 1e-9, "{k}: {x:?}");
            assert!(r.abs() < 1e-12 && !env.terminated(&x));
        }
    }

    /// Zero tracking error at the trim attitude, with the trim rotor speeds, stays put in
    /// the moving frame for 5 s: in f64 to 1e-9, and with the trim action as the f32 the
    /// policy would send (a* rounded to f32: 2e-11 of Ω) to 1e-6.
    #[test]
    fn equilibrium_with_its_trim_stays_put() {
        let env = Quadrotor::tracking();
        let eq = env.spec().equilibrium.clone();
        assert_eq!(eq[THETA], env.trim().pitch);
        let mut x = eq.clone();
        for _ in 0..250 {
            env.advance(&mut x, [env.trim().rotor_speed; 4], DT);
        }
        let drift: Vec<f64> = x.iter().zip(&eq).map(|(a, b)| a - b).collect();
        assert!(max_abs(&drift) < 1e-9, "{drift:?}");
        let mut y = eq.clone();
        for _ in 0..250 {
            let r = env.step(&mut y, &env.trim_action());
            assert!(r.abs() < 1e-12 && !env.terminated(&y));
        }
        let drift: Vec<f64> = y.iter().zip(&eq).map(|(a, b)| a - b).collect();
        assert!(max_abs(&drift) < 1e-6, "{drift:?}");
        // Level at hover speed instead, the drag slows it down: the trim matters.
        let mut z = [0.0; 12];
        for _ in 0..50 {
            env.step(&mut z, &HOVER);
        }
        assert!(z[EV] < -0.1 && z[EX] < -0.05, "{z:?}");
    }

    #[test]
    fn observation_of_the_equilibrium_is_zero_error() {
        let env = Quadrotor::tracking();
        let mut o = [1.0f32; 13];
        env.observe(&env.spec().equilibrium, &mut o);
        assert_eq!(o[..6], [0.0; 6]);
        let theta = env.trim().pitch as f32;
        assert_eq!(o[6..], [0.0, theta, 0.0, 1.0, 0.0, 0.0, 0.0]);
        let s = [
            0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7, -0.8, 0.9, 1.0, -1.1, 1.2,
        ];
        env.observe(&s, &mut o);
        let sc = (0.9f64.sin() as f32, 0.9f64.cos() as f32);
        assert_eq!(
            o,
            [0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7, -0.8, sc.0, sc.1, 1.0, -1.1, 1.2]
        );
    }

    /// The torque formulas are the moments of the rotors' thrusts (r_i × k·Ω_i²·e_z, with
    /// the rotors on the stated arms) plus their drag torques (∓b·Ω_i²·e_z, against each
    /// rotor's spin: 1 and 3 clockwise seen from above, 2 and 4 counter-clockwise).
    #[test]
    fn torques_are_the_moments_of_the_stated_rotors() {
        let arms = [[ARM, 0.0], [0.0, ARM], [-ARM, 0.0], [0.0, -ARM]];
        // Spin direction along z: clockwise seen from above is −z.
        let spin = [-1.0, 1.0, -1.0, 1.0];
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        for _ in 0..100 {
            let omega: [f64; 4] = std::array::from_fn(|_| rng.gen_range(420.0..820.0));
            let mut moment = [0.0; 3];
            for i in 0..4 {
                let f = THRUST_FACTOR * omega[i] * omega[i];
                // (rx, ry, 0) × (0, 0, f) = (ry·f, −rx·f, 0).
                moment[0] += arms[i][1] * f;
                moment[1] -= arms[i][0] * f;
                moment[2] -= spin[i] * DRAG_TORQUE_FACTOR * omega[i] * omega[i];
            }
            let tau = rotor_torques(omega);
            for k in 0..3 {
                assert!(
                    (tau[k] - moment[k]).abs() < 1e-15,
                    "{k}: {tau:?} {moment:?}"
                );
            }
        }
    }

    /// Runs `steps` steps of `action` from hover on the hovering quadrotor.
    fn fly(action: [f32; 4], steps: usize) -> [f64; 12] {
        let env = hovering();
        let mut x = [0.0; 12];
        for _ in 0..steps {
            env.step(&mut x, &action);
        }
        x
    }

    #[test]
    fn raising_all_four_rotors_climbs_straight_up() {
        let mut x = [0.0; 12];
        let env = hovering();
        let mut climb = 0.0;
        for _ in 0..50 {
            env.step(&mut x, &[0.1; 4]);
            assert!(x[EV + 2] > climb, "{x:?}");
            climb = x[EV + 2];
        }
        assert!(x[EX + 2] > 0.1, "{x:?}");
        // Nothing else moves, exactly: equal rotors give no torque.
        let others: Vec<f64> = (0..12)
            .filter(|&k| k != 2 && k != 5)
            .map(|k| x[k])
            .collect();
        assert_eq!(others, vec![0.0; 10]);
        let y = fly([-0.1; 4], 50);
        assert!(y[EX + 2] < -0.1 && y[EV + 2] < 0.0, "{y:?}");
    }

    /// Rotor speeds whose squares are Ω_h² + Δ·`signs`: a pure torque command (the total
    /// thrust stays the weight, and a pair changed in opposite ways adds no yaw torque).
    fn pure(signs: [f64; 4], delta: f64) -> [f64; 4] {
        let h2 = hover_rotor_speed().powi(2);
        signs.map(|s| (h2 + s * delta).sqrt())
    }

    /// The hovering quadrotor after 0.1 s of `omega`, then 0.2 s of hover speed.
    fn kick(omega: [f64; 4]) -> ([f64; 12], [f64; 12]) {
        let env = hovering();
        let mut x = [0.0; 12];
        for _ in 0..5 {
            env.advance(&mut x, omega, DT);
        }
        let after_kick = x;
        for _ in 0..10 {
            env.advance(&mut x, [hover_rotor_speed(); 4], DT);
        }
        (after_kick, x)
    }

    /// Rotor 2 (+y arm) up and 4 (−y) down: +τ_φ rolls +φ, the thrust tilts towards −y,
    /// and the body accelerates along −y (sinking a little, tilted); x, pitch and yaw do
    /// not move (to rounding). As actions
    /// (±0.05 on rotors 2 and 4, which also adds a slight −τ_ψ, Ω² being convex), the
    /// same signs.
    #[test]
    fn a_roll_command_rolls_plus_phi_and_moves_towards_minus_y() {
        let (k, x) = kick(pure([0.0, 1.0, 0.0, -1.0], 2e4));
        assert!(k[RATES] > 0.0 && k[PHI] > 0.0, "{k:?}");
        assert!(
            x[PHI] > 0.1 && x[EV + 1] < -0.05 && x[EX + 1] < 0.0,
            "{x:?}"
        );
        // Tilted, the same thrust holds less of the weight: it sinks a little.
        assert!(x[EV + 2] < 0.0, "{x:?}");
        for i in [EX, EV, THETA, PSI, RATES + 1, RATES + 2] {
            assert!(x[i].abs() < 1e-12, "{i}: {x:?}");
        }
        let y = fly([0.0, 0.05, 0.0, -0.05], 15);
        assert!(y[PHI] > 0.1 && y[RATES] > 0.0 && y[EV + 1] < -0.05, "{y:?}");
        let y = fly([0.0, -0.05, 0.0, 0.05], 15);
        assert!(y[PHI] < -0.1 && y[RATES] < 0.0 && y[EV + 1] > 0.05, "{y:?}");
    }

    /// Rotor 3 (−x arm) up and 1 (+x) down: +τ_θ pitches +θ, the thrust tilts towards
    /// +x, and the body accelerates along +x (sinking a little); y, roll and yaw do not
    /// move (to rounding).
    #[test]
    fn a_pitch_command_pitches_plus_theta_and_moves_towards_plus_x() {
        let (k, x) = kick(pure([-1.0, 0.0, 1.0, 0.0], 2e4));
        assert!(k[RATES + 1] > 0.0 && k[THETA] > 0.0, "{k:?}");
        assert!(x[THETA] > 0.1 && x[EV] > 0.05 && x[EX] > 0.0, "{x:?}");
        assert!(x[EV + 2] < 0.0, "{x:?}");
        for i in [EX + 1, EV + 1, PHI, PSI, RATES, RATES + 2] {
            assert!(x[i].abs() < 1e-12, "{i}: {x:?}");
        }
        let y = fly([-0.05, 0.0, 0.05, 0.0], 15);
        assert!(
            y[THETA] > 0.1 && y[RATES + 1] > 0.0 && y[EV] > 0.05,
            "{y:?}"
        );
        let y = fly([0.05, 0.0, -0.05, 0.0], 15);
        assert!(
            y[THETA] < -0.1 && y[RATES + 1] < 0.0 && y[EV] < -0.05,
            "{y:?}"
        );
    }

    /// Rotors 1 and 3 up, 2 and 4 down: +τ_ψ yaws +ψ (counter-clockwise seen from
    /// above); roll, pitch and the position do not move (the pairs give no roll or pitch
    /// torque at all).
    #[test]
    fn a_yaw_command_yaws_plus_psi() {
        let (k, x) = kick(pure([1.0, -1.0, 1.0, -1.0], 1e5));
        assert!(k[RATES + 2] > 0.0 && x[PSI] > 0.1, "{x:?}");
        for i in [EX, EX + 1, EV, EV + 1, PHI, THETA, RATES, RATES + 1] {
            assert_eq!(x[i], 0.0, "{i}: {x:?}");
        }
        assert!(x[EX + 2].abs() < 1e-9, "{x:?}");
        let y = fly([0.1, -0.1, 0.1, -0.1], 25);
        assert!(y[RATES + 2] > 0.0 && y[PSI] > 0.05, "{y:?}");
        let y = fly([-0.1, 0.1, -0.1, 0.1], 25);
        assert!(y[RATES + 2] < 0.0 && y[PSI] < -0.05, "{y:?}");
    }

    /// Level, with the thrust exactly balancing gravity and an initial velocity (hovering
    /// reference, so e_v is the velocity): the kinetic energy falls at every step, as the
    /// linear drag's exact solution ξ̇(t) = ξ̇₀·e^(−A·t/m) says, which it follows.
    #[test]
    fn drag_dissipates_kinetic_energy() {
        let env = hovering();
        let v0 = [1.5, -0.8, 0.6];
        let mut x = [0.0; 12];
        x[EV..EV + 3].copy_from_slice(&v0);
        let energy = |x: &[f64; 12]| 0.5 * MASS * x[EV..EV + 3].iter().map(|v| v * v).sum::<f64>();
        let mut last = energy(&x);
        for k in 1..=250 {
            env.step(&mut x, &HOVER);
            let e = energy(&x);
            assert!(e < last, "{k}: {e} ≥ {last}");
            last = e;
            let decay = (-LINEAR_DRAG[0] * k as f64 * DT / MASS).exp();
            for i in 0..3 {
                assert!((x[EV + i] - v0[i] * decay).abs() < 1e-9, "{k}: {x:?}");
            }
        }
        assert!(
            last < 0.01
                * energy(&{
                    let mut y = [0.0; 12];
                    y[EV..EV + 3].copy_from_slice(&v0);
                    y
                })
        );
    }

    /// Luukkonen's R = R_z(ψ)·R_y(θ)·R_x(φ), body to inertial, written out.
    fn rotation(x: &[f64]) -> [[f64; 3]; 3] {
        let (sf, cf) = x[PHI].sin_cos();
        let (st, ct) = x[THETA].sin_cos();
        let (sp, cp) = x[PSI].sin_cos();
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    }

    /// R is the product of the three elementary rotations, and at any attitude, at rest,
    /// the thrust accelerates the body along R's third column (the body z axis), with
    /// T/m = k·ΣΩ²/m, gravity on top.
    #[test]
    fn thrust_acts_along_the_body_z_axis() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(6);
        for _ in 0..200 {
            let mut x = [0.0f64; 12];
            for angle in &mut x[PHI..PHI + 3] {
                *angle = rng.gen_range(-1.2..1.2);
            }
            let (sf, cf) = x[PHI].sin_cos();
            let (st, ct) = x[THETA].sin_cos();
            let (sp, cp) = x[PSI].sin_cos();
            let rz = [[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]];
            let ry = [[ct, 0.0, st], [0.0, 1.0, 0.0], [-st, 0.0, ct]];
            let rx = [[1.0, 0.0, 0.0], [0.0, cf, -sf], [0.0, sf, cf]];
            let mul = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| -> [[f64; 3]; 3] {
                std::array::from_fn(|i| {
                    std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum())
                })
            };
            let r = rotation(&x);
            let product = mul(mul(rz, ry), rx);
            for i in 0..3 {
                for j in 0..3 {
                    assert!((r[i][j] - product[i][j]).abs() < 1e-15);
                }
            }
            let w = rng.gen_range(420.0..820.0);
            let d = derivative(&x, [w; 4], 0.0);
            let per_mass = 4.0 * THRUST_FACTOR * w * w / MASS;
            for i in 0..3 {
                let expect = per_mass * r[i][2] - if i == 2 { GRAVITY } else { 0.0 };
                assert!((d[EV + i] - expect).abs() < 1e-13, "{i}: {d:?}");
            }
        }
    }

    /// Torque-free tumbling (equal rotors), with the attitude and body rates both moving:
    /// the angular momentum in the inertial frame, R(η)·I·ν, is constant. This checks the
    /// Euler equations' gyroscopic term, W_η⁻¹ and R against one another (a sign error
    /// in any of them breaks it), as does the rotational energy ½·νᵀ·I·ν.
    #[test]
    fn torque_free_rotation_conserves_angular_momentum() {
        let env = hovering();
        let mut x = [0.0; 12];
        x[PHI..PHI + 3].copy_from_slice(&[0.2, -0.3, 0.5]);
        x[RATES..RATES + 3].copy_from_slice(&[1.0, -0.7, 2.0]);
        let momentum = |x: &[f64; 12]| -> [f64; 3] {
            let r = rotation(x);
            let l: [f64; 3] = std::array::from_fn(|k| INERTIA[k] * x[RATES + k]);
            std::array::from_fn(|i| (0..3).map(|j| r[i][j] * l[j]).sum())
        };
        let energy = |x: &[f64; 12]| {
            0.5 * (0..3)
                .map(|k| INERTIA[k] * x[RATES + k].powi(2))
                .sum::<f64>()
        };
        let (l0, e0) = (momentum(&x), energy(&x));
        let size = l0.iter().map(|l| l * l).sum::<f64>().sqrt();
        let (mut drift, mut spent) = (0.0f64, 0.0f64);
        for _ in 0..50 {
            env.step(&mut x, &HOVER);
            let l = momentum(&x);
            let d = (0..3).map(|i| (l[i] - l0[i]).powi(2)).sum::<f64>().sqrt();
            drift = drift.max(d / size);
            spent = spent.max((energy(&x) - e0).abs() / e0);
        }
        eprintln!("torque-free 1 s: |ΔL|/|L| ≤ {drift:.1e}, |ΔE|/E ≤ {spent:.1e}");
        assert!(drift < 1e-6 && spent < 1e-6, "{drift} {spent}");
        // It did tumble: p and q swapped into each other (r stays, Ixx = Iyy), and ψ
        // turned by more than a radian.
        assert!(
            (x[RATES] - 1.0).abs() > 0.1 && (x[PSI] - 0.5).abs() > 1.0,
            "{x:?}"
        );
    }

    /// Halving the step divides the error of a 1 s flight by about 2⁴ = 16 (RK4 is
    /// fourth order), through all the couplings: a tilted, turning quadrotor with
    /// unequal rotors and a moving reference.
    #[test]
    fn rk4_converges_at_fourth_order() {
        let env = Quadrotor::tracking();
        let omega = [640.0, 600.0, 655.0, 590.0];
        let fly = |h: f64| {
            let mut x = [
                0.3, -0.2, 0.1, 0.5, -0.4, 0.2, 0.2, -0.15, 0.4, 0.8, -0.6, 0.5,
            ];
            for _ in 0..(1.0 / h).round() as usize {
                env.advance(&mut x, omega, h);
            }
            x
        };
        let [a, b, c] = [fly(DT), fly(DT / 2.0), fly(DT / 4.0)];
        let diff = |u: &[f64; 12], v: &[f64; 12]| -> f64 {
            u.iter()
                .zip(v)
                .map(|(p, q)| (p - q).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let (coarse, fine) = (diff(&a, &b), diff(&b, &c));
        let ratio = coarse / fine;
        eprintln!(
            "RK4: |x(dt) − x(dt/2)| = {coarse:.3e}, halved again {fine:.3e}, ratio {ratio:.1}"
        );
        assert!((13.0..19.0).contains(&ratio), "{ratio}");
        assert!(coarse > 1e-9 && coarse < 1e-4, "{coarse}");
    }

    #[test]
    fn psi_wraps_to_minus_pi_pi_and_canonicalize_agrees() {
        assert_eq!(wrap_angle(0.3), 0.3);
        assert_eq!(wrap_angle(PI), PI);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-15);
        assert!((wrap_angle(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-15);
        // Yawing through π wraps ψ and nothing else.
        let env = hovering();
        let mut x = [0.0; 12];
        x[PSI] = 3.13;
        x[RATES + 2] = 2.0;
        env.step(&mut x, &HOVER);
        assert!((x[PSI] - (3.17 - 2.0 * PI)).abs() < 1e-12, "{x:?}");
        let mut y = [0.0; 12];
        y[PSI] = 3.5;
        env.canonicalize(&mut y);
        assert!((y[PSI] - (3.5 - 2.0 * PI)).abs() < 1e-15);
    }

    #[test]
    fn crashing_or_diverging_terminates() {
        let env = Quadrotor::tracking();
        let eq = env.spec().equilibrium.clone();
        assert!(!env.terminated(&eq));
        for (k, v, ends) in [
            (EX, 4.99, false),
            (EX + 1, -5.01, true),
            (EX + 2, 4.9, false),
            (EX + 2, -1.99, false),
            (EX + 2, -2.01, true),
            (PHI, 1.19, false),
            (THETA, -1.21, true),
            (PSI, 3.0, false),
            (RATES + 2, 15.1, true),
            (RATES, -14.9, false),
            (EV, f64::NAN, true),
            (PSI, f64::INFINITY, true),
        ] {
            let mut s = eq.clone();
            s[k] = v;
            assert_eq!(env.terminated(&s), ends, "{k} = {v}");
        }
        // All rotors at minimum from 1 m above the reference falls to the ground within
        // 2 s; the step that lands pays the penalty.
        let mut x = eq.clone();
        x[EX + 2] = 1.0;
        let mut t = 0;
        let last = loop {
            let r = env.step(&mut x, &[-1.0; 4]);
            t += 1;
            if env.terminated(&x) {
                break r;
            }
        };
        assert!(x[EX + 2] < -REFERENCE_ALTITUDE && t < 100, "{t}: {x:?}");
        assert!(last < -CRASH_PENALTY, "{last}");
    }

    #[test]
    fn actions_beyond_the_bounds_are_clipped() {
        let env = Quadrotor::tracking();
        let start = [
            0.3, -0.2, 0.1, 0.5, -0.4, 0.2, 0.2, -0.15, 0.4, 0.8, -0.6, 0.5,
        ];
        let (mut a, mut b) = (start, start);
        let ra = env.step(&mut a, &[1.0, -1.0, 0.0, 1.0]);
        let rb = env.step(&mut b, &[7.0, f32::NEG_INFINITY, 0.0, 1.0001]);
        assert_eq!((a, ra), (b, rb));
        // A NaN action is not hidden: the flight ends.
        let mut c = start;
        env.step(&mut c, &[0.0, f32::NAN, 0.0, 0.0]);
        assert!(env.terminated(&c), "{c:?}");
        assert_eq!(
            Quadrotor::rotor_speeds(&[1.0, -1.0, 0.0, 0.5]),
            [
                hover_rotor_speed() + 200.0,
                hover_rotor_speed() - 200.0,
                hover_rotor_speed(),
                hover_rotor_speed() + 100.0
            ]
        );
    }

    #[test]
    fn reset_draws_inside_the_stated_box_and_covers_it() {
        let env = Quadrotor::tracking();
        let eq = env.spec().equilibrium.clone();
        let half = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2];
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut x = [0.0; 12];
        let mut widest = [0.0f64; 12];
        for _ in 0..2000 {
            env.reset(&mut rng, &mut x);
            for k in 0..12 {
                let d = (x[k] - eq[k]).abs();
                assert!(d < half[k], "{k}: {x:?}");
                widest[k] = widest[k].max(d / half[k]);
            }
            assert!(!env.terminated(&x));
            // The reset box lies inside the domain.
            for (k, &(lo, hi)) in env.spec().domain.iter().enumerate() {
                assert!(lo < x[k] && x[k] < hi, "{k}");
            }
        }
        assert!(widest.iter().all(|&w| w > 0.99), "{widest:?}");
    }

    #[test]
    fn registered_as_quadrotor() {
        let env = crate::make("quadrotor").unwrap();
        let sp = env.spec();
        assert_eq!(sp.id, "quadrotor");
        assert_eq!((sp.state_dim, sp.obs_dim, sp.act_dim), (12, 13, 4));
        assert_eq!((sp.dt, sp.max_episode_steps), (DT, MAX_EPISODE_STEPS));
        assert_eq!(sp.equilibrium, Quadrotor::tracking().spec().equilibrium);
        assert_eq!(
            (sp.action_low.clone(), sp.action_high.clone()),
            (vec![-1.0; 4], vec![1.0; 4])
        );
        assert!(crate::ENV_IDS.contains(&"quadrotor"));
    }

    #[test]
    fn domain_is_the_stated_box_with_psi_periodic() {
        let env = Quadrotor::tracking();
        let sp = env.spec();
        let th = env.trim().pitch;
        assert_eq!(sp.domain[0], (-1.5, 1.5));
        assert_eq!(sp.domain[5], (-1.0, 1.0));
        assert_eq!(sp.domain[PHI], (-0.5, 0.5));
        assert_eq!(sp.domain[THETA], (th - 0.5, th + 0.5));
        assert_eq!(sp.domain[PSI], (-PI, PI));
        assert_eq!(sp.domain[RATES + 2], (-1.0, 1.0));
        assert_eq!(
            sp.periodic,
            (0..12).map(|k| k == PSI).collect::<Vec<bool>>()
        );
        assert!(sp.invariant.iter().all(|&b| !b));
        // No state of the domain has already crashed: its corners are all in the air.
        for corner in 0..(1u32 << 12) {
            let s: Vec<f64> = (0..12)
                .map(|k| {
                    let (lo, hi) = sp.domain[k];
                    if corner >> k & 1 == 1 {
                        hi
                    } else {
                        lo
                    }
                })
                .collect();
            assert!(!env.terminated(&s), "{s:?}");
        }
    }

    /// The observation map is 1-Lipschitz: sampled pairs of states (across the ψ wrap
    /// too) are never further apart in observation than in state.
    #[test]
    fn observation_lipschitz_bound_holds() {
        let env = Quadrotor::tracking();
        let sp = env.spec();
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let (mut o1, mut o2) = ([0.0f32; 13], [0.0f32; 13]);
        let mut worst = 0.0f64;
        for _ in 0..5000 {
            let a: Vec<f64> = sp.domain.iter().map(|r| rng.gen_range(r.0..r.1)).collect();
            let mut b = a.clone();
            for x in b.iter_mut() {
                *x += rng.gen_range(-0.1..0.1);
            }
            env.canonicalize(&mut b);
            env.observe(&a, &mut o1);
            env.observe(&b, &mut o2);
            let mut d_psi = (a[PSI] - b[PSI]).abs();
            d_psi = d_psi.min(2.0 * PI - d_psi);
            let ds = (0..12)
                .map(|k| if k == PSI { d_psi } else { a[k] - b[k] })
                .map(|d| d * d)
                .sum::<f64>()
                .sqrt();
            let dobs = o1
                .iter()
                .zip(&o2)
                .map(|(p, q)| (*p as f64 - *q as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            worst = worst.max(dobs / ds);
        }
        // Up to the observation's f32 rounding.
        assert!(worst <= sp.observation_lipschitz * (1.0 + 1e-5), "{worst}");
    }

    /// The cascaded PD controller the tests use, from the observation and the model's
    /// constants ([`pd_with`] with kp = 4 /s², kd = 4 /s, the feed-forward, yaw at
    /// 2 rad/s).
    fn pd_controller(obs: &[f32], v_ref: f64) -> [f32; 4] {
        pd_with(obs, v_ref, 4.0, 4.0, 1.0, 2.0)
    }

    /// A cascaded PD controller. Outer loop: the desired acceleration −kp·e − kd·e_v plus
    /// `ff` times the drag of the current velocity (fed forward), its horizontal part
    /// limited to a 0.6 rad tilt; the thrust vector m·(a + g·e_z) gives, at the current
    /// yaw, the desired roll and pitch, and the thrust that holds its vertical part at
    /// the current tilt. Inner loop: attitude PD at 12 rad/s (damping 0.8) and a yaw PD
    /// to ψ = 0 at `wy` rad/s (critically damped), as body torques I·α, mixed into Ω_i²
    /// by inverting the module doc's thrust and torque formulas. A faster yaw loop
    /// (4 rad/s) fights the position loop for rotor authority after large yaw errors;
    /// yaw is not in the cost, and the outer loop works at any yaw.
    fn pd_with(obs: &[f32], v_ref: f64, kp: f64, kd: f64, ff: f64, wy: f64) -> [f32; 4] {
        let o: Vec<f64> = obs.iter().map(|&x| x as f64).collect();
        let velocity = [o[3] + v_ref, o[4], o[5]];
        let mut acc: [f64; 3] = std::array::from_fn(|i| {
            -kp * o[i] - kd * o[3 + i] + ff * LINEAR_DRAG[i] * velocity[i] / MASS
        });
        let horizontal = acc[0].hypot(acc[1]);
        let max_horizontal = (GRAVITY + acc[2].max(-0.5 * GRAVITY)) * 0.6f64.tan();
        if horizontal > max_horizontal {
            acc[0] *= max_horizontal / horizontal;
            acc[1] *= max_horizontal / horizontal;
        }
        let f = [
            MASS * acc[0],
            MASS * acc[1],
            MASS * (acc[2] + GRAVITY).max(0.3 * GRAVITY),
        ];
        let norm = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        let (spsi, cpsi) = (o[8], o[9]);
        let psi = spsi.atan2(cpsi);
        let phi_d = ((spsi * f[0] - cpsi * f[1]) / norm).asin();
        let theta_d = (cpsi * f[0] + spsi * f[1]).atan2(f[2]);
        let (phi, theta) = (o[6], o[7]);
        // Thrust along the current body z that gives f's vertical part.
        let thrust = f[2] / (phi.cos() * theta.cos());
        let (wa, za, zy) = (12.0, 0.8, 1.0);
        let alpha = [
            wa * wa * (phi_d - phi) - 2.0 * za * wa * o[10],
            wa * wa * (theta_d - theta) - 2.0 * za * wa * o[11],
            -wy * wy * psi - 2.0 * zy * wy * o[12],
        ];
        let tau: [f64; 3] = std::array::from_fn(|k| INERTIA[k] * alpha[k]);
        let (t4, lk2, b4) = (
            thrust / (4.0 * THRUST_FACTOR),
            2.0 * ARM * THRUST_FACTOR,
            4.0 * DRAG_TORQUE_FACTOR,
        );
        let sq = [
            t4 - tau[1] / lk2 + tau[2] / b4,
            t4 + tau[0] / lk2 - tau[2] / b4,
            t4 + tau[1] / lk2 + tau[2] / b4,
            t4 - tau[0] / lk2 - tau[2] / b4,
        ];
        sq.map(|s| ((s.max(0.0).sqrt() - hover_rotor_speed()) / ROTOR_SPEED_RANGE) as f32)
    }

    /// Runs `controller` for `episodes` resets (or uniform starts over the domain) of
    /// `env`; returns the returns, and the final position error (∞ if it crashed).
    fn fly_episodes(
        env: &Quadrotor,
        episodes: usize,
        seed: u64,
        uniform: bool,
        controller: impl Fn(&[f32]) -> [f32; 4],
    ) -> (Vec<f64>, Vec<f64>) {
        let sp = env.spec();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (mut returns, mut finals) = (Vec::new(), Vec::new());
        let mut x = [0.0; 12];
        let mut obs = [0.0f32; 13];
        for _ in 0..episodes {
            if uniform {
                for (v, r) in x.iter_mut().zip(&sp.domain) {
                    *v = rng.gen_range(r.0..r.1);
                }
            } else {
                env.reset(&mut rng, &mut x);
            }
            let mut ret = 0.0;
            let mut end = 0.0;
            for _ in 0..sp.max_episode_steps {
                env.observe(&x, &mut obs);
                ret += env.step(&mut x, &controller(&obs));
                end = x[..3].iter().map(|e| e * e).sum::<f64>().sqrt();
                if env.terminated(&x) {
                    end = f64::INFINITY;
                    break;
                }
            }
            returns.push(ret);
            finals.push(end);
        }
        (returns, finals)
    }

    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len() as f64
    }

    /// The task is feasible: the cascaded PD controller keeps every episode from the
    /// reset box in the air, ends within 2 cm of the reference, and its mean return clears
    /// `solved_return`; from uniform starts over the whole domain (any yaw) it still
    /// recovers almost always.
    #[test]
    fn pd_controller_stabilises_the_tracking() {
        let env = Quadrotor::tracking();
        let v = env.reference_speed();
        let (returns, finals) = fly_episodes(&env, 100, 1, false, |o| pd_controller(o, v));
        let worst = finals.iter().cloned().fold(0.0, f64::max);
        eprintln!(
            "quadrotor PD: mean return {:.2} (min {:.2}), worst final |e| {worst:.4} m",
            mean(&returns),
            returns.iter().cloned().fold(f64::INFINITY, f64::min)
        );
        assert!(worst < 0.02, "{worst}");
        assert!(mean(&returns) >= env.spec().solved_return);
        let (returns, finals) = fly_episodes(&env, 200, 2, true, |o| pd_controller(o, v));
        let recovered = finals.iter().filter(|&&e| e < 0.02).count();
        eprintln!(
            "quadrotor PD from uniform domain starts: mean return {:.2} (min {:.2}), \
             {recovered}/200 within 2 cm at the end",
            mean(&returns),
            returns.iter().cloned().fold(f64::INFINITY, f64::min)
        );
        assert!(recovered >= 196, "{recovered}");
        // What the threshold asks for: half the outer loop's bandwidth (1 rad/s,
        // kp = 1, kd = 2) falls short of it; without the drag feed-forward (a steady lag
        // of 0.13 m behind the reference) the controller still clears it.
        let (slow, _) = fly_episodes(&env, 100, 1, false, |o| pd_with(o, v, 1.0, 2.0, 1.0, 2.0));
        let (lag, _) = fly_episodes(&env, 100, 1, false, |o| pd_with(o, v, 4.0, 4.0, 0.0, 2.0));
        eprintln!(
            "quadrotor PD at 1 rad/s: mean return {:.2}; without feed-forward {:.2}",
            mean(&slow),
            mean(&lag)
        );
        assert!(mean(&slow) < env.spec().solved_return);
        assert!(mean(&lag) >= env.spec().solved_return);
    }

    /// The rule behind [`CRASH_PENALTY`]: every step in the air costs less than
    /// COST_RATE·dt·C, anywhere short of the crash limits and with any action, so a crash
    /// at any step costs more than any rest of the episode in the air. Checked on states
    /// sampled out to the limits (and beyond the domain's velocities), and on the
    /// issue's example: hovering 2 m off the reference for the whole 10 s costs less than
    /// crashing on the first step (with the old unbounded cost it cost 800, against a
    /// crash price of 200).
    #[test]
    fn a_crash_costs_more_than_any_rest_of_the_flight() {
        let env = Quadrotor::tracking();
        let bound = COST_RATE * DT * COST_CAP;
        assert!(CRASH_PENALTY >= bound * MAX_EPISODE_STEPS as f64);
        assert_eq!(CRASH_PENALTY, 400.0);
        let mut rng = rand::rngs::StdRng::seed_from_u64(13);
        let limits = [
            POSITION_LIMIT,
            POSITION_LIMIT,
            POSITION_LIMIT,
            10.0,
            10.0,
            10.0,
            TILT_LIMIT,
            TILT_LIMIT,
            PI,
            RATE_LIMIT,
            RATE_LIMIT,
            RATE_LIMIT,
        ];
        let mut worst = 0.0f64;
        for _ in 0..20_000 {
            let mut x: [f64; 12] = std::array::from_fn(|k| rng.gen_range(-limits[k]..limits[k]));
            let a: [f32; 4] = std::array::from_fn(|_| rng.gen_range(-1.5f32..1.5));
            let r = env.step(&mut x, &a);
            if env.terminated(&x) {
                assert!(r < -CRASH_PENALTY, "{r}");
            } else {
                assert!(r <= 0.0 && r > -bound, "{r} {x:?}");
                worst = worst.min(r);
            }
        }
        eprintln!("dearest step in the air: {worst:.3} (bound {bound:.3})");
        // Near the reference the cost is the unsaturated one to 1 %.
        let mut x = env.spec().equilibrium.clone();
        x[EX] = 0.1;
        let r = env.step(&mut x, &env.trim_action());
        assert!((r / (-COST_RATE * DT * 0.01) - 1.0).abs() < 0.01, "{r}");
        // 2 m off (hovering beside a hovering reference, where it stays put): 500 steps
        // cost less than one crash.
        let hover = hovering();
        let mut y = [0.0; 12];
        y[EX + 1] = 2.0;
        let mut ret = 0.0;
        for _ in 0..MAX_EPISODE_STEPS {
            ret += hover.step(&mut y, &HOVER);
            assert!(!hover.terminated(&y));
        }
        eprintln!(
            "2 m off for 10 s: {ret:.1}; a crash: < {:.1}",
            -CRASH_PENALTY
        );
        assert!(ret > -CRASH_PENALTY, "{ret}");
    }

    /// From anywhere in the domain, crashing on purpose (all rotors at the minimum, or
    /// full roll torque to flip over) returns less than the PD controller's recovery:
    /// [`CRASH_PENALTY`] makes ending the flight never the cheap way out.
    #[test]
    fn crashing_costs_more_than_recovering() {
        let env = Quadrotor::tracking();
        let sp = env.spec();
        let v = env.reference_speed();
        let mut rng = rand::rngs::StdRng::seed_from_u64(12);
        let episode = |x0: &[f64; 12], policy: &dyn Fn(&[f32]) -> [f32; 4]| -> (f64, bool) {
            let (mut x, mut ret, mut o) = (*x0, 0.0, [0.0f32; 13]);
            for _ in 0..sp.max_episode_steps {
                env.observe(&x, &mut o);
                ret += env.step(&mut x, &policy(&o));
                if env.terminated(&x) {
                    return (ret, true);
                }
            }
            (ret, false)
        };
        let mut margin = f64::INFINITY;
        for _ in 0..500 {
            let x0: [f64; 12] =
                std::array::from_fn(|k| rng.gen_range(sp.domain[k].0..sp.domain[k].1));
            let (recover, crashed) = episode(&x0, &|o| pd_controller(o, v));
            assert!(!crashed, "{x0:?}");
            for crash in [[-1.0f32; 4], [0.0, 1.0, 0.0, -1.0]] {
                let (ret, crashed) = episode(&x0, &|_| crash);
                assert!(crashed, "{x0:?} {crash:?}");
                margin = margin.min(recover - ret);
            }
        }
        eprintln!("crashing costs at least {margin:.1} more than the PD's recovery");
        assert!(margin > 0.0, "{margin}");
    }
}
