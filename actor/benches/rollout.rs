//! Actor throughput: pendulum env steps per second with batched policy inference
//! (normalise → 3→64→64→1 tanh MLP → Gaussian sample → log-prob → env step), on one
//! thread. `cargo bench -p polyc-actor --bench rollout`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use envs::VecEnv;
use nn::{DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_actor::Rollout;
use rand::rngs::StdRng;
use rand::SeedableRng;

fn policy() -> Policy {
    let mut rng = StdRng::seed_from_u64(0);
    Policy {
        squashed: None,
        version: 0,
        norm: RunningNorm::new(3, 10.0, true),
        mean: Mlp::new(&[3, 64, 64, 1], 0.01, &mut rng),
        dist: DiagGaussian::new(1, 0.0),
    }
}

fn bench(c: &mut Criterion) {
    let p = policy();
    let mut g = c.benchmark_group("actor_rollout");
    for &(n_envs, mean) in &[(16usize, false), (64, false), (256, false), (64, true)] {
        let n_steps = 64;
        g.throughput(Throughput::Elements((n_envs * n_steps) as u64));
        let label = format!(
            "{n_envs}envs{}",
            if mean { "+mean_transitions" } else { "" }
        );
        g.bench_function(BenchmarkId::new("pendulum", label), |b| {
            let env = envs::make("pendulum").unwrap();
            let mut ro = Rollout::new(VecEnv::new(env, n_envs, 1), mean);
            let mut rng = StdRng::seed_from_u64(2);
            b.iter(|| ro.collect(&p, n_steps, &mut rng));
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
