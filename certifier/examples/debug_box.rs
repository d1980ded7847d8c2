use envs::interval::{Iv, Tv};
use polyc_certifier::grid::{Candidate, CriticCandidate};
use polyc_certifier::sound::bounds::{ActionError, ClosedLoopBound};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let bytes = std::fs::read(&a[1]).unwrap();
    let ckpt: proto::Checkpoint = proto::decode(&bytes).unwrap();
    let env = envs::make(&ckpt.env).unwrap();
    let policy = nn::Policy::from_checkpoint(&ckpt).unwrap();
    let critic = CriticCandidate(nn::Critic::from_checkpoint(&ckpt).unwrap());
    let cl = ClosedLoopBound::new(env.as_ref(), &policy).unwrap();
    let v: Vec<f64> = a[2..6].iter().map(|s| s.parse().unwrap()).collect();
    let (lo, hi) = (vec![v[0], v[2]], vec![v[1], v[3]]);
    let c = vec![0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
    let xs = Tv::box_coordinates(&lo, &hi);
    let cs: Vec<Tv> = c.iter().map(|&v| Tv::constant(Iv::point(v), 0)).collect();
    let (ux, fx) = cl.step(&xs, 1, 2, ActionError::Widen);
    let (uc, fc) = cl.step(&cs, 1, 0, ActionError::Exact);
    println!("u(X) = {:?}\nu(c) = {:?}", ux[0], uc[0].v);
    println!(
        "F(X) = {:?}\n     {:?}\nF(c) = {:?} {:?}",
        fx[0], fx[1], fc[0].v, fc[1].v
    );
    let e = env.as_ref();
    let vx = critic.enclose(e, &xs, 1, 2).unwrap()[0];
    let vfx = critic.enclose(e, &fx, 1, 2).unwrap()[0];
    let vc = critic.enclose(e, &cs, 1, 0).unwrap()[0];
    let vfc = critic.enclose(e, &fc, 1, 0).unwrap()[0];
    println!(
        "V(X) = {:?}\nV(c) = {:?}\nV(F(X)) = {:?}\nV(F(c)) = {:?}",
        vx, vc.v, vfx, vfc.v
    );
}
