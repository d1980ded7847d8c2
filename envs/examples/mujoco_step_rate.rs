//! Raw env steps per second of `hopper` and `walker2d` on the calling thread (one core):
//! uniformly random actions in [−1, 1], a reset whenever an episode terminates or reaches
//! its 1000 steps, as a rollout worker runs them. `envs/mujoco/step_rate.py` measures
//! gymnasium's `env.step` the same way, for comparison.
//!
//! ```sh
//! eval "$(envs/mujoco/setup.sh)"
//! cargo run --release -p polyc-envs --features mujoco --example mujoco_step_rate [seconds per env]
//! ```

use polyc_envs::make;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::time::{Duration, Instant};

fn main() -> anyhow::Result<()> {
    let seconds: f64 = match std::env::args().nth(1) {
        Some(s) => s.parse()?,
        None => 5.0,
    };
    for id in ["hopper", "walker2d"] {
        let env = make(id)?;
        let sp = env.spec().clone();
        let mut rng = StdRng::seed_from_u64(0);
        let mut state = vec![0.0; sp.state_dim];
        let mut obs = vec![0.0f32; sp.obs_dim];
        let mut action = vec![0.0f32; sp.act_dim];
        env.reset(&mut rng, &mut state);
        let (mut steps, mut episodes, mut t) = (0u64, 0u64, 0u32);
        let start = Instant::now();
        let budget = Duration::from_secs_f64(seconds);
        while start.elapsed() < budget {
            for _ in 0..1000 {
                action
                    .iter_mut()
                    .for_each(|a| *a = rng.gen_range(-1.0..1.0));
                env.step(&mut state, &action);
                env.observe(&state, &mut obs);
                steps += 1;
                t += 1;
                if env.terminated(&state) || t >= sp.max_episode_steps {
                    env.reset(&mut rng, &mut state);
                    (episodes, t) = (episodes + 1, 0);
                }
            }
        }
        let wall = start.elapsed().as_secs_f64();
        println!(
            "{id}: {:.0} env steps/s ({steps} steps, {episodes} episodes, {wall:.1} s, one thread)",
            steps as f64 / wall
        );
    }
    Ok(())
}
