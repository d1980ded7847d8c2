//! The certificate pictures: decoded and inspected, not just written.
//!
//! Landscapes are made by hand (a real certificate's landscape whose cells are then
//! overwritten), so each test knows exactly which cells violate and which are certified.

use envs::{Env, EnvSpec};
use nn::{DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::grid::{certify, CertifyConfig, Landscape};
use polyc_certifier::plot::{self, Caption, PlotOptions};
use rand::RngCore;
use std::sync::Arc;

/// A policy whose mean is 0 everywhere.
fn zero_policy(obs_dim: usize) -> Policy {
    let sizes = [obs_dim, 4, 1];
    Policy {
        squashed: None,
        version: 0,
        norm: RunningNorm::new(obs_dim, 10.0, false),
        mean: Mlp::from_flat(&sizes, &vec![0.0; obs_dim * 4 + 4 + 4 + 1]).unwrap(),
        dist: DiagGaussian::new(1, 0.0),
    }
}

fn quick_config(n: usize) -> CertifyConfig {
    CertifyConfig {
        mode: polyc_certifier::Mode::Almost,
        grid: vec![n, n],
        mc_trials: 20,
        mc_horizon: 50,
        roa_samples: 20,
        roa_horizon: 50,
        ..CertifyConfig::default()
    }
}

/// The uncontrolled pendulum certified with LQR's quadratic: a real landscape (upright
/// is unstable without torque, so it has violations and does not validate).
fn pendulum_landscape(n: usize) -> (Arc<dyn Env>, Landscape, Caption) {
    let env = envs::make("pendulum").unwrap();
    let q = polyc_certifier::candidates::lqr(env.as_ref()).unwrap();
    let (cert, land) = certify(&env, &zero_policy(3), &q, &quick_config(n), "t", 7).unwrap();
    (env, land, Caption::of(&cert))
}

/// A hand-made 2-D landscape on the pendulum's domain: V = (θ/π)² + (θ̇/8)², violations
/// in a disc of radius `blob` (in those scaled units) around (0.5, 0.5), certified
/// {V ≤ 0.25}.
fn bowl(n: usize, blob: f64) -> (EnvSpec, Landscape) {
    let (env, mut land, _) = pendulum_landscape(21);
    let spec = env.spec().clone();
    land.grid = vec![n, n];
    land.values.clear();
    land.lie.clear();
    land.violating.clear();
    land.certified.clear();
    for i in 0..n {
        for j in 0..n {
            let (u, v) = (
                -1.0 + 2.0 * (i as f64 + 0.5) / n as f64,
                -1.0 + 2.0 * (j as f64 + 0.5) / n as f64,
            );
            let value = u * u + v * v;
            land.values.push(value);
            land.lie.push(-value);
            land.violating
                .push(((u - 0.5).powi(2) + (v - 0.5).powi(2)).sqrt() < blob);
            land.certified.push(value <= 0.25);
        }
    }
    land.c1 = Some(0.02);
    land.c2 = Some(0.25);
    (spec, land)
}

fn caption() -> Caption {
    Caption {
        env: "pendulum".into(),
        version: 3,
        candidate: "critic".into(),
        mode: "almost".into(),
        verdict: "validated".into(),
        rate_a: 0.1,
        certified_fraction: 0.2,
        empirical_roa: 0.9,
    }
}

/// (width, height, RGB pixels).
fn decode(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = dec.read_info().expect("a PNG header");
    let mut buf = vec![0; reader.output_buffer_size().expect("sized")];
    let info = reader.next_frame(&mut buf).expect("PNG data");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// With `POLYC_PLOT_DUMP=DIR`, the pictures tests draw are also written there to look at.
fn dump(name: &str, bytes: &[u8]) {
    if let Some(dir) = std::env::var_os("POLYC_PLOT_DUMP") {
        runfiles::write_atomic(&std::path::Path::new(&dir).join(name), bytes).unwrap();
    }
}

fn count(px: &[u8], pred: impl Fn(u8, u8, u8) -> bool) -> usize {
    px.chunks_exact(3)
        .filter(|p| pred(p[0], p[1], p[2]))
        .count()
}

fn red(r: u8, g: u8, b: u8) -> bool {
    r >= 180 && g <= 80 && b <= 80
}

/// Pixels of the plot area, roughly: the picture less the title band, the legend panel,
/// margins and axis label areas.
fn plot_area(opts: &PlotOptions) -> f64 {
    ((opts.width - 270 - 14 * 2 - 64) * (opts.height - 64 - 14 * 2 - 48)) as f64
}

#[test]
fn landscape_png_has_the_size_asked_for_and_red_exactly_where_cells_violate() {
    let opts = PlotOptions {
        width: 900,
        height: 700,
        ..PlotOptions::default()
    };
    let cap = caption();
    for blob in [0.0, 0.15, 0.3] {
        let (spec, land) = bowl(201, blob);
        let bytes = plot::landscape_png(&land, &spec, &cap, &opts).unwrap();
        dump(&format!("bowl-{blob}.png"), &bytes);
        let (w, h, px) = decode(&bytes);
        assert_eq!((w, h), (900, 700));
        let reds = count(&px, red);
        let frac = land.violating.iter().filter(|&&v| v).count() as f64 / land.values.len() as f64;
        if blob == 0.0 {
            assert_eq!(frac, 0.0);
            assert_eq!(reds, 0, "no violating cell, yet {reds} red pixels");
        } else {
            // The violating cells' share of the plot area, give or take the legend
            // swatch and the estimate of the plot area's margins.
            let expect = frac * plot_area(&opts);
            eprintln!("blob {blob}: {reds} red pixels, expected about {expect:.0}");
            assert!(
                reds as f64 > 0.8 * expect && (reds as f64) < 1.25 * expect + 400.0,
                "blob {blob}: {reds} red pixels, expected about {expect:.0}"
            );
        }
        // The certified set is drawn (light blue fill) whether or not cells violate.
        assert!(count(&px, |r, g, b| (r, g, b) == (190, 215, 240)) > 1000);
    }
}

#[test]
fn a_real_landscape_with_violations_is_red_where_it_violates() {
    let (env, land, cap) = pendulum_landscape(101);
    assert!(
        land.violating.iter().any(|&v| v),
        "the uncontrolled pendulum must violate"
    );
    let opts = PlotOptions::default();
    let png = plot::landscape_png(&land, env.spec(), &cap, &opts).unwrap();
    dump("uncontrolled-lqr.png", &png);
    let (w, h, px) = decode(&png);
    assert_eq!((w, h), (opts.width, opts.height));
    let frac = land.violating.iter().filter(|&&v| v).count() as f64 / land.values.len() as f64;
    let reds = count(&px, red) as f64;
    let expect = frac * plot_area(&opts);
    eprintln!("{reds} red pixels, expected about {expect:.0}");
    assert!(
        reds > 0.8 * expect && reds < 1.25 * expect + 400.0,
        "{reds} red pixels, expected about {expect:.0}"
    );
}

#[test]
fn landscape_svg_is_well_formed_and_holds_the_contours_and_the_certified_outline() {
    let (spec, land) = bowl(151, 0.1);
    let opts = PlotOptions::default();
    let svg = plot::landscape_svg(&land, &spec, &caption(), &opts).unwrap();
    let doc = roxmltree::Document::parse(&svg).expect("well-formed SVG");
    let root = doc.root_element();
    assert_eq!(root.tag_name().name(), "svg");
    assert_eq!(root.attribute("width"), Some("1000"));
    let polylines = |stroke: &str| {
        doc.descendants()
            .filter(|n| n.has_tag_name("polyline") && n.attribute("stroke") == Some(stroke))
            .collect::<Vec<_>>()
    };
    // Level sets of V (dark grey): the bowl's level sets are closed rings, one each
    // (the legend adds one short sample line).
    let levels = polylines("#282828");
    assert!(
        levels.len() > opts.contour_levels,
        "{} level-set polylines for {} levels",
        levels.len(),
        opts.contour_levels
    );
    assert!(levels
        .iter()
        .any(|p| p.attribute("points").unwrap().split(' ').count() > 50));
    // The certified set's outline (blue) is a polyline around the set.
    assert!(!polylines("#1F55B4").is_empty(), "no certified outline");
    // Axis labels are the state names.
    let texts: Vec<&str> = doc.descendants().filter_map(|n| n.text()).collect();
    for name in ["theta", "theta_dot"] {
        assert!(
            texts.iter().any(|t| t.trim() == name),
            "no axis label {name}"
        );
    }
    assert!(
        texts.iter().any(|t| t.contains("VALIDATED")),
        "no verdict in the title"
    );
}

/// x' = x + Δt·k·x in three dimensions, ignoring the action: stable for k < 0.
struct Linear3 {
    k: f64,
    spec: EnvSpec,
}

impl Linear3 {
    fn new(k: f64) -> Self {
        let mut spec = envs::make("pendulum").unwrap().spec().clone();
        spec.id = "linear3";
        spec.obs_dim = 3;
        spec.state_dim = 3;
        spec.state_names = vec!["x", "y", "z"];
        spec.domain = vec![(-1.0, 1.0), (-2.0, 2.0), (-3.0, 3.0)];
        spec.equilibrium = vec![0.0, 0.0, 0.0];
        spec.dt = 0.05;
        Self { k, spec }
    }
}

impl Env for Linear3 {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&self, _rng: &mut dyn RngCore, state: &mut [f64]) {
        state.fill(0.5);
    }
    fn observe(&self, state: &[f64], obs: &mut [f32]) {
        for (o, s) in obs.iter_mut().zip(state) {
            *o = *s as f32;
        }
    }
    fn step(&self, s: &mut [f64], _action: &[f32]) -> f64 {
        for x in s.iter_mut() {
            *x += self.spec.dt * self.k * *x;
        }
        0.0
    }
}

/// A 3-D landscape on Linear3's domain whose only violations lie in the z-plane of the
/// equilibrium (the slice), in a blob around (x, y) = (0.5, 1).
fn landscape_3d(n: [usize; 3]) -> Landscape {
    let (_, mut land, _) = pendulum_landscape(21);
    let env = Linear3::new(-1.0);
    land.grid = n.to_vec();
    land.domain = env.spec.domain.clone();
    let total: usize = n.iter().product();
    land.values = vec![0.0; total];
    land.lie = vec![0.0; total];
    land.violating = vec![false; total];
    land.certified = vec![false; total];
    let centre = |k: usize, i: usize| {
        let (lo, hi) = land.domain[k];
        lo + (i as f64 + 0.5) * (hi - lo) / n[k] as f64
    };
    let z_eq = n[2] / 2; // odd count: the middle cell holds z = 0
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                let idx = (i * n[1] + j) * n[2] + k;
                let (x, y, z) = (centre(0, i), centre(1, j), centre(2, k));
                let v = x * x + (y / 2.0).powi(2) + (z / 3.0).powi(2);
                land.values[idx] = v;
                land.certified[idx] = v <= 0.3;
                land.violating[idx] =
                    k == z_eq && ((x - 0.5).powi(2) + (y - 1.0).powi(2)).sqrt() < 0.3;
            }
        }
    }
    land.c1 = Some(0.01);
    land.c2 = Some(0.3);
    land
}

#[test]
fn slices_go_through_the_equilibrium_on_the_axes_asked_for() {
    let land = landscape_3d([41, 41, 41]);
    let s = plot::Slice::through(&land, [0, 1], &[0.0, 0.0, 0.0]).unwrap();
    assert_eq!(s.n, [41, 41]);
    assert_eq!(s.fixed.len(), 1);
    assert_eq!(s.fixed[0].0, 2);
    assert!(s.fixed[0].1.abs() < 1e-12, "slice at z = {}", s.fixed[0].1);
    assert!(
        s.violating.iter().any(|&v| v),
        "the blob lies in the z = 0 plane"
    );
    // Off the equilibrium's plane there are no violations.
    let off = plot::Slice::through(&land, [0, 1], &[0.0, 0.0, 1.5]).unwrap();
    assert!(off.violating.iter().all(|&v| !v));
    // On (x, z) through y = 0 the blob (around y = 1) is not cut.
    let xz = plot::Slice::through(&land, [0, 2], &[0.0, 0.0, 0.0]).unwrap();
    assert_eq!(xz.range, [(-1.0, 1.0), (-3.0, 3.0)]);
    assert!(xz.violating.iter().all(|&v| !v));
    assert!(xz.certified.iter().any(|&c| c));

    let err = plot::Slice::through(&land, [1, 1], &[0.0; 3]).unwrap_err();
    assert!(err.to_string().contains("1,1"), "{err}");
}

#[test]
fn a_3d_landscape_draws_as_a_slice_with_its_name_and_red_where_the_slice_violates() {
    let land = landscape_3d([41, 41, 41]);
    let env = Linear3::new(-1.0);
    let cap = caption();
    let xy = PlotOptions::default();
    let png = plot::landscape_png(&land, &env.spec, &cap, &xy).unwrap();
    dump("slice-xy.png", &png);
    let (_, _, px) = decode(&png);
    assert!(
        count(&px, red) > 1000,
        "the z = 0 slice has a violation blob"
    );
    let xz = PlotOptions {
        axes: [0, 2],
        ..PlotOptions::default()
    };
    let (_, _, px) = decode(&plot::landscape_png(&land, &env.spec, &cap, &xz).unwrap());
    assert_eq!(count(&px, red), 0, "the y = 0 slice has no violation");
    let svg = plot::landscape_svg(&land, &env.spec, &cap, &xz).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let texts: Vec<&str> = doc.descendants().filter_map(|n| n.text()).collect();
    assert!(
        texts.iter().any(|t| t.contains("slice at y = 0.000")),
        "{texts:?}"
    );
    assert!(texts.iter().any(|t| t.trim() == "z"));

    let bad = PlotOptions {
        axes: [0, 3],
        ..PlotOptions::default()
    };
    let err = plot::landscape_png(&land, &env.spec, &cap, &bad).unwrap_err();
    assert!(err.to_string().contains("axes 0,3"), "{err}");
}

#[test]
fn phase_plane_trajectories_converge_for_a_stable_system_and_not_for_an_unstable_one() {
    let land = landscape_3d([21, 21, 21]);
    let opts = PlotOptions {
        starts_per_axis: 6,
        horizon: 200,
        ..PlotOptions::default()
    };
    let orange = |r: u8, g: u8, b: u8| r >= 200 && (90..=150).contains(&g) && b <= 40;
    for (k, converge) in [(-1.0, true), (0.5, false)] {
        let env = Linear3::new(k);
        let trajs = plot::trajectories(&env, &zero_policy(3), &opts).unwrap();
        assert_eq!(trajs.len(), 36);
        assert!(
            trajs.iter().all(|t| t.converged == converge),
            "k = {k}: {} of 36 converged",
            trajs.iter().filter(|t| t.converged).count()
        );
        // Starts spread over the (x, y) plane, z at the equilibrium.
        assert!(trajs.iter().any(|t| t.start.0 < -0.5) && trajs.iter().any(|t| t.start.1 > 1.0));
        let png = plot::phase_png(&land, &env.spec, &trajs, &caption(), &opts).unwrap();
        dump(&format!("phase-{k}.png"), &png);
        let (w, h, px) = decode(&png);
        assert_eq!((w, h), (opts.width, opts.height));
        // Not-converged trajectories are orange; beyond the legend's sample line
        // (22 px) there is orange only when some trajectory diverges.
        let o = count(&px, orange);
        if converge {
            assert!(o < 60, "{o} orange pixels with every trajectory converging");
        } else {
            assert!(o > 1000, "{o} orange pixels with no trajectory converging");
        }
        let svg = plot::phase_svg(&land, &env.spec, &trajs, &caption(), &opts).unwrap();
        roxmltree::Document::parse(&svg).expect("well-formed SVG");
    }
}

#[test]
fn bad_picture_sizes_are_refused_naming_the_value() {
    let (spec, land) = bowl(31, 0.0);
    let opts = PlotOptions {
        width: 10,
        ..PlotOptions::default()
    };
    let err = plot::landscape_png(&land, &spec, &caption(), &opts).unwrap_err();
    assert!(err.to_string().contains("10x760"), "{err}");
}

#[test]
fn pictures_are_written_temp_then_rename() {
    let dir = std::env::temp_dir().join(format!("polyc-plot-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (env, land, cap) = pendulum_landscape(31);
    let opts = PlotOptions {
        starts_per_axis: 3,
        horizon: 20,
        ..PlotOptions::default()
    };
    let pics = plot::Pictures::render(env.as_ref(), &zero_policy(3), &land, &cap, &opts).unwrap();
    let paths = pics.write_to(&dir).unwrap();
    let names: Vec<String> = paths
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        ["landscape.png", "landscape.svg", "phase.png", "phase.svg"]
    );
    for p in &paths {
        assert!(
            std::fs::metadata(p).unwrap().len() > 1000,
            "{}",
            p.display()
        );
    }
    decode(&std::fs::read(dir.join("phase.png")).unwrap());
    // No temp files are left behind.
    let left: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
