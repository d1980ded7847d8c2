//! Picture rendering time: the landscape of a 301×301 (and 1000×1000) Pendulum
//! certificate as PNG and as SVG, and the phase plane (100 trajectories of 400 steps,
//! rendered to PNG). `cargo bench -p polyc-certifier --bench plot`

use criterion::{criterion_group, criterion_main, Criterion};
use nn::{DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::grid::{certify, CertifyConfig};
use polyc_certifier::plot::{self, Caption, PlotOptions};
use rand::rngs::StdRng;
use rand::SeedableRng;

fn bench(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(0);
    let policy = Policy {
        squashed: None,
        version: 0,
        norm: RunningNorm::new(3, 10.0, false),
        mean: Mlp::new(&[3, 64, 64, 1], 0.01, &mut rng),
        dist: DiagGaussian::new(1, 0.0),
    };
    let env = envs::make("pendulum").unwrap();
    // LQR's quadratic on a (nearly) uncontrolled pendulum: a landscape with large
    // violation regions and many level-set vertices, i.e. not the cheap case.
    let q = polyc_certifier::candidates::lqr(env.as_ref()).unwrap();
    let opts = PlotOptions::default();
    let mut g = c.benchmark_group("certifier_plot");
    g.sample_size(10);
    for n in [301usize, 1000] {
        let cfg = CertifyConfig {
            mode: polyc_certifier::Mode::Almost,
            grid: vec![n, n],
            mc_trials: 10,
            roa_samples: 10,
            ..CertifyConfig::default()
        };
        let (cert, land) = certify(&env, &policy, &q, &cfg, "bench", 0).unwrap();
        let cap = Caption::of(&cert);
        g.bench_function(format!("landscape_png_{n}x{n}"), |b| {
            b.iter(|| plot::landscape_png(&land, env.spec(), &cap, &opts).unwrap())
        });
        g.bench_function(format!("landscape_svg_{n}x{n}"), |b| {
            b.iter(|| plot::landscape_svg(&land, env.spec(), &cap, &opts).unwrap())
        });
        if n == 301 {
            g.bench_function("phase_trajectories_and_png", |b| {
                b.iter(|| {
                    let t = plot::trajectories(env.as_ref(), &policy, &opts).unwrap();
                    plot::phase_png(&land, env.spec(), &t, &cap, &opts).unwrap()
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
