//! polyc's `hopper` and `walker2d` reproduce gymnasium's Hopper-v5 and Walker2d-v5 bit for
//! bit (only with the `mujoco` feature: `cargo nextest run --release -p polyc-envs
//! --features mujoco`).
//!
//! What it checks: from each recorded start (qpos, qvel; a zero warm start, as gymnasium's
//! reset leaves it) and under the recorded actions, every step's reward, termination flag
//! and x position, and the observation wherever one was recorded, equal gymnasium's
//! exactly: tolerance zero, compared as f64 bit patterns. Both run the same MuJoCo build
//! (PyPI's `mujoco==3.17.0` wheel's library), and polyc's state carries the solver's warm
//! start (see `envs/src/mujoco.rs`), so nothing but a difference in the step can part
//! them. The data are `envs/tests/data/*.csv`, written by `envs/mujoco/record_golden.py`
//! from gymnasium 1.4.0; every case runs on past its fall, and each environment's cases
//! must include terminations, healthy steps, and a healthy step followed by a terminal one.

use std::collections::BTreeMap;
use std::path::Path;

/// One recorded step of a case.
struct Step {
    step: u32,
    terminated: bool,
    reward: f64,
    x_position: f64,
    /// The actions as integers k for float32(k / 1000).
    action_per_mille: Vec<i32>,
    /// Gymnasium's observation (f64), where recorded.
    obs: Option<Vec<f64>>,
}

struct Case {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    steps: Vec<Step>,
}

fn read_csv(name: &str) -> Vec<Vec<String>> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name);
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    text.lines()
        .skip(1)
        .map(|line| line.split(',').map(str::to_string).collect())
        .collect()
}

/// Rust's `str::parse::<f64>` rounds correctly, so Python's repr comes back exactly.
fn f(s: &str) -> f64 {
    s.parse()
        .unwrap_or_else(|e| panic!("not a number {s:?}: {e}"))
}

fn load(id: &str, nq: usize, nv: usize, nu: usize) -> BTreeMap<u32, Case> {
    let mut cases = BTreeMap::new();
    for row in read_csv(&format!("{id}_starts.csv")) {
        assert_eq!(row.len(), 1 + nq + nv, "{id} starts");
        let nums: Vec<f64> = row[1..].iter().map(|s| f(s)).collect();
        cases.insert(
            row[0].parse().unwrap(),
            Case {
                qpos: nums[..nq].to_vec(),
                qvel: nums[nq..].to_vec(),
                steps: Vec::new(),
            },
        );
    }
    for row in read_csv(&format!("{id}_steps.csv")) {
        let obs_dim = nq - 1 + nv;
        assert_eq!(row.len(), 5 + nu + obs_dim, "{id} steps");
        let obs = &row[5 + nu..];
        let step = Step {
            step: row[1].parse().unwrap(),
            terminated: match row[2].as_str() {
                "0" => false,
                "1" => true,
                other => panic!("terminated {other:?}"),
            },
            reward: f(&row[3]),
            x_position: f(&row[4]),
            action_per_mille: row[5..5 + nu].iter().map(|s| s.parse().unwrap()).collect(),
            obs: (!obs[0].is_empty()).then(|| obs.iter().map(|s| f(s)).collect()),
        };
        cases
            .get_mut(&row[0].parse().unwrap())
            .expect("a step of a case without a start")
            .steps
            .push(step);
    }
    cases
}

/// Where polyc parts from gymnasium, if it does: `(case, step, what, ours, theirs)`.
type Mismatch = (u32, u32, &'static str, f64, f64);

fn replay(id: &str) {
    let env = polyc_envs::make(id).unwrap();
    let sp = env.spec().clone();
    let (nu, obs_dim) = (sp.act_dim, sp.obs_dim);
    // The state is nq + 2 nv long, the observation nq − 1 + nv.
    let nv = sp.state_dim - obs_dim - 1;
    let nq = sp.state_dim - 2 * nv;
    assert_eq!(nq - 1 + nv, obs_dim);
    let cases = load(id, nq, nv, nu);
    assert_eq!(cases.len(), 4, "{id}");
    let (mut steps, mut terminal, mut healthy, mut falls, mut observed) = (0, 0, 0, 0, 0);
    let mut first_mismatch: Option<Mismatch> = None;
    let mut note = |m: Mismatch| {
        first_mismatch.get_or_insert(m);
    };
    for (&c, case) in &cases {
        let mut state = case.qpos.clone();
        state.extend(&case.qvel);
        state.extend(std::iter::repeat_n(0.0, nv));
        let mut was_healthy = !env.terminated(&state);
        assert!(was_healthy, "{id} case {c} starts unhealthy");
        for (t, s) in case.steps.iter().enumerate() {
            assert_eq!(s.step as usize, t + 1, "{id} case {c}: steps in order");
            let action: Vec<f32> = s
                .action_per_mille
                .iter()
                .map(|&k| (k as f64 / 1000.0) as f32)
                .collect();
            let reward = env.step(&mut state, &action);
            let terminated = env.terminated(&state);
            if reward.to_bits() != s.reward.to_bits() {
                note((c, s.step, "reward", reward, s.reward));
            }
            if state[0].to_bits() != s.x_position.to_bits() {
                note((c, s.step, "x position", state[0], s.x_position));
            }
            if terminated != s.terminated {
                note((
                    c,
                    s.step,
                    "terminated",
                    terminated as u8 as f64,
                    s.terminated as u8 as f64,
                ));
            }
            if let Some(theirs) = &s.obs {
                observed += 1;
                // Gymnasium's f64 observation against polyc's state, coordinate by coordinate
                // as gymnasium builds it (qpos without x, qvel clipped to ±10)…
                let ours_f64: Vec<f64> = state[1..nq]
                    .iter()
                    .copied()
                    .chain(state[nq..nq + nv].iter().map(|v| v.clamp(-10.0, 10.0)))
                    .collect();
                for (k, (&o, &g)) in ours_f64.iter().zip(theirs).enumerate() {
                    if o.to_bits() != g.to_bits() {
                        note((c, s.step, "observation (f64)", o, g));
                        eprintln!("{id} case {c} step {}: obs {k} {o:e} vs {g:e}", s.step);
                    }
                }
                // …and the f32 observation the networks see, which is gymnasium's rounded.
                let mut obs = vec![0.0f32; obs_dim];
                env.observe(&state, &mut obs);
                for (&o, &g) in obs.iter().zip(theirs) {
                    if o.to_bits() != (g as f32).to_bits() {
                        note((c, s.step, "observation (f32)", o as f64, g));
                    }
                }
            }
            steps += 1;
            terminal += terminated as u32;
            healthy += !terminated as u32;
            falls += (was_healthy && terminated) as u32;
            was_healthy = !terminated;
        }
    }
    if let Some((c, t, what, ours, theirs)) = first_mismatch {
        panic!(
            "{id}: polyc parts from gymnasium first at case {c} step {t}: {what} {ours:e} (polyc) vs {theirs:e} (gymnasium), a difference of {:e}",
            ours - theirs
        );
    }
    eprintln!(
        "{id}: {steps} steps of {} cases identical to gymnasium's ({healthy} healthy, {terminal} terminal, {falls} falls, {observed} observations compared)",
        cases.len()
    );
    // The data exercise what they should: both kinds of step, and falls.
    assert!(steps >= 1500, "{id}: {steps} steps");
    assert!(
        healthy >= 100 && terminal >= 100,
        "{id}: {healthy} healthy, {terminal} terminal"
    );
    assert!(falls >= 3, "{id}: {falls} falls");
    assert!(observed >= 150, "{id}: {observed} observations");
}

#[test]
fn hopper_reproduces_gymnasiums_hopper_v5_bit_for_bit() {
    replay("hopper");
}

#[test]
fn walker2d_reproduces_gymnasiums_walker2d_v5_bit_for_bit() {
    replay("walker2d");
}
