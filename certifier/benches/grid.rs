//! Certifier throughput: grid cells per second (V at the cell centre, one closed-loop
//! step with the policy mean, V at the successor), batched and spread over all cores.
//! `cargo bench -p polyc-certifier --bench grid`

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use nn::{Critic, DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::grid::evaluate_cells;
use polyc_certifier::CriticCandidate;
use rand::rngs::StdRng;
use rand::SeedableRng;

fn bench(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(0);
    let norm = RunningNorm::new(3, 10.0, true);
    let policy = Policy {
        squashed: None,
        version: 0,
        norm: norm.clone(),
        mean: Mlp::new(&[3, 64, 64, 1], 0.01, &mut rng),
        dist: DiagGaussian::new(1, 0.0),
    };
    let critic = CriticCandidate(Critic {
        norm,
        net: Mlp::new(&[3, 64, 64, 1], 1.0, &mut rng),
    });
    let env = envs::make("pendulum").unwrap();
    let mut g = c.benchmark_group("certifier_grid");
    g.sample_size(10);
    for n in [301usize, 1000] {
        g.throughput(Throughput::Elements((n * n) as u64));
        g.bench_function(format!("pendulum_{n}x{n}"), |b| {
            b.iter(|| evaluate_cells(env.as_ref(), &policy, &critic, &[n, n]))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
