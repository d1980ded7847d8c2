//! Learner throughput: one full POLYC update (critic epochs + PPO epochs on policy and
//! value) on a 4096-transition pendulum batch collected by a real rollout.
//! Throughput is transitions per update; divide by `epochs` (10) for "per PPO epoch".
//! `cargo bench -p polyc-learner --bench update`

use actor::Rollout;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use envs::VecEnv;
use nn::Policy;
use polyc_learner::{Polyc, PolycConfig, Segment};
use rand::rngs::StdRng;
use rand::SeedableRng;

fn bench(c: &mut Criterion) {
    let env = envs::make("pendulum").unwrap();
    let spec = env.spec().clone();
    let mut eq = vec![0.0f32; 3];
    env.observe(&spec.equilibrium, &mut eq);
    let mut g = c.benchmark_group("learner_update");
    g.sample_size(10);
    for (name, cfg) in [
        ("polyc_default", PolycConfig::default()),
        (
            "ppo_beta0_no_critic",
            PolycConfig {
                beta: 0.0,
                critic_epochs: 0,
                ..PolycConfig::default()
            },
        ),
    ] {
        let agent = Polyc::new(cfg, &spec, eq.clone(), 0);
        let policy = Policy {
            squashed: None,
            version: 0,
            norm: agent.norm.clone(),
            mean: agent.policy.clone(),
            dist: agent.dist.clone(),
        };
        let mut ro = Rollout::new(VecEnv::new(env.clone(), 4, 0), true);
        let b = ro.collect(&policy, 1024, &mut StdRng::seed_from_u64(1));
        g.throughput(Throughput::Elements(b.len() as u64));
        g.bench_function(name, |bench| {
            bench.iter_batched(
                || agent.clone(),
                |mut a| {
                    let seg = Segment::of(&b);
                    a.update(&[seg]).unwrap()
                },
                criterion::BatchSize::LargeInput,
            );
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
