//! What the proto tests share: a small valid message of each kind to start from.

use polyc_proto::TransitionBatch;

/// A valid two-environment, three-step Pendulum batch.
pub fn batch() -> TransitionBatch {
    let n = 2 * 3;
    TransitionBatch {
        worker: "w0".into(),
        incarnation: 7,
        seq: 4,
        policy_version: 7,
        env: "pendulum".into(),
        n_envs: 2,
        n_steps: 3,
        obs_dim: 3,
        act_dim: 1,
        obs: (0..n * 3).map(|i| i as f32 * 0.1).collect(),
        actions: vec![0.5; n],
        log_probs: vec![-1.0; n],
        rewards: vec![-2.0; n],
        next_obs: vec![0.25; n * 3],
        terminated: vec![false; n],
        truncated: vec![false, false, false, false, true, true],
        episode_returns: vec![-150.0],
        next_obs_mean: vec![0.5; n * 3],
    }
}
