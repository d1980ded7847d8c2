//! Pictures of a certificate, as PNG and SVG (Fig. 1 and Fig. 2 of Chang & Gao).
//!
//! - The *landscape* ([`landscape_png`], [`landscape_svg`]): over two state axes, the
//!   cells where the Lie-derivative condition L V < −a·V holds (light grey) and fails
//!   (red), level sets of V, the certified set {V ≤ c2} (blue) and the target set
//!   {V ≤ c1} (dashed), the equilibrium.
//! - The *phase plane* ([`phase_png`], [`phase_svg`]): closed-loop trajectories of the
//!   policy mean from a spread of starts, coloured by whether they converge, over the
//!   certified set's outline.
//!
//! For more than two state dimensions both are 2-D slices through the equilibrium on
//! two chosen axes ([`PlotOptions::axes`], default the first two). Text is drawn with
//! an embedded DejaVu Sans (no system fonts: the release image has none), and every
//! picture is a pure function of its inputs, so tests can decode and inspect it.

use crate::closed_loop::closed_loop_step;
use crate::landscape::{Landscape, LandscapeKind};
use anyhow::{anyhow, bail, Context, Result};
use envs::{Env, EnvSpec};
use nn::Policy;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use proto::status::Certificate;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// DejaVu Sans (Debian's fonts-dejavu-core; licence in `assets/DejaVuSans-LICENSE.txt`).
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
/// The family name the font is registered under; SVG viewers use their own sans-serif.
const FAMILY: &str = "sans-serif";

const HOLDS: RGBColor = RGBColor(222, 222, 222);
const VIOLATES: RGBColor = RGBColor(214, 39, 40);
const CERT_FILL: RGBColor = RGBColor(190, 215, 240);
const CERT_LINE: RGBColor = RGBColor(31, 85, 180);
const LEVEL_LINE: RGBColor = RGBColor(40, 40, 40);
const CONVERGED: RGBColor = RGBColor(60, 60, 60);
const DIVERGED: RGBColor = RGBColor(230, 120, 0);
const LEGEND_W: u32 = 270;
const TITLE_H: u32 = 64;

fn ensure_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_err() {
            panic!("the embedded DejaVuSans.ttf does not parse as a font");
        }
    });
}

/// What to draw and how large.
#[derive(Clone, Debug)]
pub struct PlotOptions {
    /// Picture size in pixels (the SVG uses the same user units).
    pub width: u32,
    pub height: u32,
    /// The two state axes drawn across and up; other axes are fixed at the equilibrium.
    pub axes: [usize; 2],
    /// Level sets of V drawn in the landscape.
    pub contour_levels: usize,
    /// Phase plane: trajectories start on a `starts_per_axis` × `starts_per_axis` grid.
    pub starts_per_axis: usize,
    /// Phase plane: closed-loop steps simulated from each start.
    pub horizon: usize,
    /// Phase plane: a trajectory has converged when, for its last 20 steps, every
    /// coordinate is within this fraction of the domain width of the equilibrium.
    pub converge_tolerance_fraction: f64,
}

impl Default for PlotOptions {
    fn default() -> Self {
        Self {
            width: 1000,
            height: 760,
            axes: [0, 1],
            contour_levels: 6,
            starts_per_axis: 10,
            horizon: 400,
            converge_tolerance_fraction: 0.05,
        }
    }
}

impl PlotOptions {
    /// Rejects settings that cannot draw `spec`'s state space, naming the value.
    pub fn validate(&self, spec: &EnvSpec) -> Result<()> {
        if !(480..=8192).contains(&self.width) || !(360..=8192).contains(&self.height) {
            bail!(
                "picture size {}x{} must be between 480x360 and 8192x8192 pixels",
                self.width,
                self.height
            );
        }
        let [a, b] = self.axes;
        let d = spec.state_dim;
        if a >= d || b >= d || a == b {
            bail!(
                "axes {a},{b} must be two different state axes of {} (0..{}: {})",
                spec.id,
                d.saturating_sub(1),
                spec.state_names.join(", ")
            );
        }
        if self.starts_per_axis == 0 || self.starts_per_axis > 100 {
            bail!(
                "starts per axis {} must be in 1..=100",
                self.starts_per_axis
            );
        }
        if !(self.converge_tolerance_fraction > 0.0 && self.converge_tolerance_fraction < 1.0) {
            bail!(
                "convergence tolerance {} must be in (0, 1)",
                self.converge_tolerance_fraction
            );
        }
        Ok(())
    }
}

/// The words and numbers a picture's title and legend show.
#[derive(Clone, Debug, Default)]
pub struct Caption {
    pub env: String,
    pub version: u64,
    pub candidate: String,
    pub mode: String,
    pub verdict: String,
    pub rate_a: f64,
    pub certified_fraction: f64,
    pub empirical_roa: f64,
}

impl Caption {
    pub fn of(cert: &Certificate) -> Self {
        Self {
            env: cert.env.clone(),
            version: cert.checkpoint_version,
            candidate: cert.candidate.clone(),
            mode: cert.mode.clone(),
            verdict: cert.verdict.clone(),
            rate_a: cert.rate_a,
            certified_fraction: cert.certified_volume_fraction,
            empirical_roa: cert.empirical_roa_fraction,
        }
    }

    fn title(&self) -> String {
        format!(
            "{} · checkpoint v{} · candidate: {}",
            self.env, self.version, self.candidate
        )
    }

    fn verdict_line(&self) -> String {
        let ratio = if self.empirical_roa > 0.0 {
            format!("{:.3}", self.certified_fraction / self.empirical_roa)
        } else {
            "n/a".into()
        };
        format!(
            "{} ({}): certified {:.2}% of the domain · empirical ROA {:.1}% · certified/empirical {ratio}",
            self.verdict.replace('_', " ").to_uppercase(),
            self.mode,
            100.0 * self.certified_fraction,
            100.0 * self.empirical_roa,
        )
    }
}

/// A 2-D slice of a landscape on two axes, through a point (the equilibrium): the cells
/// whose other coordinates are those of the cell holding the point.
#[derive(Clone, Debug)]
pub struct Slice {
    pub axes: [usize; 2],
    /// Cells along each drawn axis.
    pub n: [usize; 2],
    pub range: [(f64, f64); 2],
    /// Per cell, index `i * n[1] + j` (`i` across, `j` up).
    pub values: Vec<f64>,
    pub violating: Vec<bool>,
    pub certified: Vec<bool>,
    /// The other axes and the cell-centre coordinate the slice lies at.
    pub fixed: Vec<(usize, f64)>,
}

impl Slice {
    /// The slice of `land` on `axes` through `point` (one coordinate per state axis).
    pub fn through(land: &Landscape, axes: [usize; 2], point: &[f64]) -> Result<Self> {
        let d = land.grid.len();
        let total: usize = land.grid.iter().product();
        if land.domain.len() != d
            || point.len() != d
            || land.values.len() != total
            || land.violating.len() != total
            || land.certified.len() != total
        {
            bail!(
                "landscape is inconsistent: grid {:?} ({total} cells), {} domain axes, {} values, {} violation flags, {} certified flags, point of {} coordinates",
                land.grid,
                land.domain.len(),
                land.values.len(),
                land.violating.len(),
                land.certified.len(),
                point.len()
            );
        }
        let [a, b] = axes;
        if a >= d || b >= d || a == b {
            bail!("axes {a},{b} must be two different axes of a {d}-D landscape");
        }
        let mut strides = vec![1usize; d];
        for k in (0..d.saturating_sub(1)).rev() {
            strides[k] = strides[k + 1] * land.grid[k + 1];
        }
        let mut base = 0usize;
        let mut fixed = Vec::new();
        for k in 0..d {
            if k == a || k == b {
                continue;
            }
            let (lo, hi) = land.domain[k];
            let h = (hi - lo) / land.grid[k] as f64;
            let c = (((point[k] - lo) / h).floor().max(0.0) as usize).min(land.grid[k] - 1);
            base += c * strides[k];
            fixed.push((k, lo + (c as f64 + 0.5) * h));
        }
        let n = [land.grid[a], land.grid[b]];
        let mut values = Vec::with_capacity(n[0] * n[1]);
        let mut violating = Vec::with_capacity(n[0] * n[1]);
        let mut certified = Vec::with_capacity(n[0] * n[1]);
        for i in 0..n[0] {
            for j in 0..n[1] {
                let k = base + i * strides[a] + j * strides[b];
                values.push(land.values[k]);
                violating.push(land.violating[k]);
                certified.push(land.certified[k]);
            }
        }
        Ok(Self {
            axes,
            n,
            range: [land.domain[a], land.domain[b]],
            values,
            violating,
            certified,
            fixed,
        })
    }

    fn step(&self, k: usize) -> f64 {
        (self.range[k].1 - self.range[k].0) / self.n[k] as f64
    }

    /// Cell-centre coordinates along drawn axis `k`.
    fn centres(&self, k: usize) -> Vec<f64> {
        let h = self.step(k);
        (0..self.n[k])
            .map(|i| self.range[k].0 + (i as f64 + 0.5) * h)
            .collect()
    }

    fn contour(&self, field: &[f64], level: f64) -> Vec<Vec<(f64, f64)>> {
        contour(field, self.n, &self.centres(0), &self.centres(1), level)
    }

    /// The outline of the cells where `mask` holds (between in- and out-cell centres,
    /// i.e. on the cell edges).
    fn outline(&self, mask: impl Fn(usize) -> bool) -> Vec<Vec<(f64, f64)>> {
        let field: Vec<f64> = (0..self.values.len())
            .map(|k| if mask(k) { 0.0 } else { 1.0 })
            .collect();
        self.contour(&field, 0.5)
    }

    /// Rectangles (data coordinates) covering the cells where `mask` holds.
    fn cell_rects(&self, mask: impl Fn(usize) -> bool) -> Vec<[(f64, f64); 2]> {
        let (hx, hy) = (self.step(0), self.step(1));
        let (x0, y0) = (self.range[0].0, self.range[1].0);
        runs_to_rects(self.n, mask)
            .into_iter()
            .map(|(i0, i1, j0, j1)| {
                [
                    (x0 + i0 as f64 * hx, y0 + j0 as f64 * hy),
                    (x0 + i1 as f64 * hx, y0 + j1 as f64 * hy),
                ]
            })
            .collect()
    }

    fn fixed_text(&self, names: &[&str]) -> Option<String> {
        if self.fixed.is_empty() {
            return None;
        }
        let parts: Vec<String> = self
            .fixed
            .iter()
            .map(|&(k, v)| format!("{} = {v:.3}", names.get(k).copied().unwrap_or("?")))
            .collect();
        Some(format!("slice at {}", parts.join(", ")))
    }
}

/// Cells where `mask` holds as rectangles of whole cells `[i0, i1) × [j0, j1)`: runs up
/// each column, merged across columns while a run repeats exactly (so a blob is a few
/// rectangles, and an SVG stays small).
fn runs_to_rects(n: [usize; 2], mask: impl Fn(usize) -> bool) -> Vec<(usize, usize, usize, usize)> {
    let mut out = Vec::new();
    // Open rectangles: (j0, j1) → first column.
    let mut open: Vec<(usize, usize, usize)> = Vec::new();
    for i in 0..=n[0] {
        let mut runs = Vec::new();
        if i < n[0] {
            let mut j = 0;
            while j < n[1] {
                if mask(i * n[1] + j) {
                    let start = j;
                    while j < n[1] && mask(i * n[1] + j) {
                        j += 1;
                    }
                    runs.push((start, j));
                } else {
                    j += 1;
                }
            }
        }
        let mut next = Vec::with_capacity(runs.len());
        for &(j0, j1) in &runs {
            let first = open
                .iter()
                .find(|o| o.0 == j0 && o.1 == j1)
                .map(|o| o.2)
                .unwrap_or(i);
            next.push((j0, j1, first));
        }
        for o in &open {
            if !runs.iter().any(|r| r.0 == o.0 && r.1 == o.1) {
                out.push((o.2, i, o.0, o.1));
            }
        }
        open = next;
    }
    out
}

/// Marching squares: the polylines where the field sampled at `xs` × `ys` (index
/// `i * ys.len() + j`) crosses `level`, with crossings linearly interpolated along the
/// square edges and saddles resolved by the square's mean. NaN counts as above.
pub fn contour(
    field: &[f64],
    n: [usize; 2],
    xs: &[f64],
    ys: &[f64],
    level: f64,
) -> Vec<Vec<(f64, f64)>> {
    let [nx, ny] = n;
    if nx < 2 || ny < 2 || field.len() != nx * ny {
        return Vec::new();
    }
    let v = |i: usize, j: usize| field[i * ny + j];
    let below = |i: usize, j: usize| v(i, j) < level;
    // Edge ids: horizontal (i,j)–(i+1,j), then vertical (i,j)–(i,j+1).
    let h_edges = (nx - 1) * ny;
    let h_id = |i: usize, j: usize| i * ny + j;
    let v_id = |i: usize, j: usize| h_edges + i * (ny - 1) + j;
    let point = |e: usize| -> (f64, f64) {
        let ((ia, ja), (ib, jb)) = if e < h_edges {
            let (i, j) = (e / ny, e % ny);
            ((i, j), (i + 1, j))
        } else {
            let e = e - h_edges;
            let (i, j) = (e / (ny - 1), e % (ny - 1));
            ((i, j), (i, j + 1))
        };
        let (va, vb) = (v(ia, ja), v(ib, jb));
        let t = if va.is_finite() && vb.is_finite() && va != vb {
            ((level - va) / (vb - va)).clamp(0.0, 1.0)
        } else {
            0.5
        };
        (
            xs[ia] + t * (xs[ib] - xs[ia]),
            ys[ja] + t * (ys[jb] - ys[ja]),
        )
    };
    let mut segs: Vec<(usize, usize)> = Vec::new();
    for i in 0..nx - 1 {
        for j in 0..ny - 1 {
            // Corners a=(i,j), b=(i+1,j), c=(i+1,j+1), d=(i,j+1).
            let (a, b, c, d) = (
                below(i, j),
                below(i + 1, j),
                below(i + 1, j + 1),
                below(i, j + 1),
            );
            let (bottom, right, top, left) =
                (h_id(i, j), v_id(i + 1, j), h_id(i, j + 1), v_id(i, j));
            let mut crossing = Vec::with_capacity(4);
            if a != b {
                crossing.push(bottom);
            }
            if b != c {
                crossing.push(right);
            }
            if c != d {
                crossing.push(top);
            }
            if d != a {
                crossing.push(left);
            }
            match crossing.len() {
                2 => segs.push((crossing[0], crossing[1])),
                4 => {
                    let mean = (v(i, j) + v(i + 1, j) + v(i + 1, j + 1) + v(i, j + 1)) / 4.0;
                    // The corners on the centre's side are joined through the middle;
                    // the other two are cut off.
                    let a_cut = (mean < level) != a;
                    if a_cut {
                        segs.push((left, bottom));
                        segs.push((right, top));
                    } else {
                        segs.push((bottom, right));
                        segs.push((top, left));
                    }
                }
                _ => {}
            }
        }
    }
    // Chain segments sharing an edge crossing into polylines (each crossing has at most
    // two segments: the squares on either side of its edge).
    let mut at: HashMap<usize, Vec<usize>> = HashMap::new();
    for (s, &(e0, e1)) in segs.iter().enumerate() {
        at.entry(e0).or_default().push(s);
        at.entry(e1).or_default().push(s);
    }
    let mut used = vec![false; segs.len()];
    let mut lines = Vec::new();
    let walk = |start: usize, first: usize, used: &mut Vec<bool>| {
        let mut pts = vec![point(start)];
        let (mut edge, mut seg) = (start, first);
        loop {
            used[seg] = true;
            let (e0, e1) = segs[seg];
            edge = if e0 == edge { e1 } else { e0 };
            pts.push(point(edge));
            match at[&edge].iter().find(|&&s| !used[s]) {
                Some(&s) => seg = s,
                None => break,
            }
        }
        pts
    };
    // Open chains first (they start at the field's border), then closed loops.
    for s in 0..segs.len() {
        for e in [segs[s].0, segs[s].1] {
            if !used[s] && at[&e].len() == 1 {
                lines.push(walk(e, s, &mut used));
            }
        }
    }
    for s in 0..segs.len() {
        if !used[s] {
            lines.push(walk(segs[s].0, s, &mut used));
        }
    }
    lines
}

/// Contour levels of V: the values enclosing about 0.9·(m/k)² of the slice's area for
/// m = 1..k, so the level sets of a quadratic bowl come out as evenly spaced rings.
fn contour_levels(values: &[f64], k: usize) -> Vec<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() || k == 0 {
        return Vec::new();
    }
    v.sort_by(f64::total_cmp);
    let mut levels: Vec<f64> = (1..=k)
        .map(|m| {
            let f = 0.9 * (m as f64 / k as f64).powi(2);
            v[((f * v.len() as f64) as usize).min(v.len() - 1)]
        })
        .collect();
    levels.dedup();
    levels
}

/// One closed-loop trajectory projected on the drawn axes.
#[derive(Clone, Debug)]
pub struct Trajectory {
    /// Pieces of the path (split where an angle wraps or the state leaves the domain).
    pub pieces: Vec<Vec<(f64, f64)>>,
    pub start: (f64, f64),
    pub end: (f64, f64),
    pub converged: bool,
}

/// Policy-mean trajectories from a `starts_per_axis`² grid of starts over the two axes
/// (other coordinates at the equilibrium), `horizon` steps each, batched.
pub fn trajectories(env: &dyn Env, policy: &Policy, opts: &PlotOptions) -> Result<Vec<Trajectory>> {
    let sp = env.spec();
    opts.validate(sp)?;
    let d = sp.state_dim;
    let [a, b] = opts.axes;
    let k = opts.starts_per_axis;
    let n = k * k;
    let mut states = Vec::with_capacity(n * d);
    for i in 0..k {
        for j in 0..k {
            let mut s = sp.equilibrium.clone();
            for (axis, m) in [(a, i), (b, j)] {
                let (lo, hi) = sp.domain[axis];
                s[axis] = lo + (m as f64 + 0.5) * (hi - lo) / k as f64;
            }
            states.extend_from_slice(&s);
        }
    }
    let width = |axis: usize| sp.domain[axis].1 - sp.domain[axis].0;
    let inside = |s: &[f64]| {
        [a, b]
            .iter()
            .all(|&ax| (sp.domain[ax].0..=sp.domain[ax].1).contains(&s[ax]))
    };
    const SETTLE: usize = 20;
    let settle = SETTLE.min(opts.horizon.max(1));
    let mut out: Vec<Trajectory> = Vec::with_capacity(n);
    let mut near_streak = vec![0usize; n];
    let mut scratch = vec![0.0; d];
    for t in 0..n {
        let s = &states[t * d..(t + 1) * d];
        out.push(Trajectory {
            pieces: vec![vec![(s[a], s[b])]],
            start: (s[a], s[b]),
            end: (s[a], s[b]),
            converged: false,
        });
    }
    for _ in 0..opts.horizon {
        closed_loop_step(env, policy, &mut states);
        for t in 0..n {
            scratch.copy_from_slice(&states[t * d..(t + 1) * d]);
            env.canonicalize(&mut scratch);
            let near = (0..d).all(|q| {
                (scratch[q] - sp.equilibrium[q]).abs()
                    <= opts.converge_tolerance_fraction * width(q)
            });
            near_streak[t] = if near { near_streak[t] + 1 } else { 0 };
            let p = (scratch[a], scratch[b]);
            let tr = &mut out[t];
            tr.end = p;
            if !(p.0.is_finite() && p.1.is_finite() && inside(&scratch)) {
                if tr.pieces.last().is_some_and(|l| !l.is_empty()) {
                    tr.pieces.push(Vec::new());
                }
                continue;
            }
            let last = tr.pieces.last_mut().expect("one piece at least");
            let jump = last.last().is_some_and(|q| {
                (q.0 - p.0).abs() > width(a) / 2.0 || (q.1 - p.1).abs() > width(b) / 2.0
            });
            if jump {
                tr.pieces.push(vec![p]);
            } else {
                last.push(p);
            }
        }
    }
    for (tr, &streak) in out.iter_mut().zip(&near_streak) {
        tr.converged = streak >= settle;
        tr.pieces.retain(|p| !p.is_empty());
    }
    Ok(out)
}

/// Anything drawable on any plotters backend.
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>;
}

fn perr<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("drawing: {e}")
}

fn png<F: Figure>(fig: &F, w: u32, h: u32) -> Result<Vec<u8>> {
    ensure_font();
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root =
            typeset::Typeset::new(BitMapBackend::with_buffer(&mut buf, (w, h))).into_drawing_area();
        fig.draw(&root)?;
        root.present().map_err(perr)?;
    }
    let mut out = Vec::new();
    {
        let mut enc = ::png::Encoder::new(&mut out, w, h);
        enc.set_color(::png::ColorType::Rgb);
        enc.set_depth(::png::BitDepth::Eight);
        let mut wr = enc.write_header().context("encoding PNG header")?;
        wr.write_image_data(&buf).context("encoding PNG data")?;
        wr.finish().context("finishing PNG")?;
    }
    Ok(out)
}

fn svg<F: Figure>(fig: &F, w: u32, h: u32) -> Result<String> {
    ensure_font();
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (w, h)).into_drawing_area();
        fig.draw(&root)?;
        root.present().map_err(perr)?;
    }
    Ok(out)
}

fn font(size: u32) -> TextStyle<'static> {
    (FAMILY, size).into_font().color(&BLACK)
}

/// Title lines at the top, the plot on the left, the legend panel on the right.
fn split<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    lines: &[String],
) -> Result<(DrawingArea<DB, Shift>, DrawingArea<DB, Shift>)> {
    root.fill(&WHITE).map_err(perr)?;
    let (w, _) = root.dim_in_pixel();
    let (title, rest) = root.split_vertically(TITLE_H);
    for (k, line) in lines.iter().enumerate() {
        let size = if k == 0 { 20 } else { 15 };
        title
            .draw(&Text::new(
                line.clone(),
                (16, 10 + 26 * k as i32),
                font(size),
            ))
            .map_err(perr)?;
    }
    let (plot, legend) = rest.split_horizontally(w.saturating_sub(LEGEND_W));
    Ok((plot, legend))
}

/// One legend row: a swatch drawn by `swatch` at (x, y) of the row, then the text.
enum Swatch {
    Fill(RGBColor, Option<RGBColor>),
    Line(RGBColor, u32, bool),
    Cross,
    Dot(RGBColor, bool),
    None,
}

fn legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    rows: &[(Swatch, String)],
) -> Result<()> {
    let mut y = 24;
    for (sw, text) in rows {
        let (x, c) = (8, y + 8);
        match sw {
            Swatch::Fill(fill, border) => {
                area.draw(&Rectangle::new([(x, y), (x + 22, y + 16)], fill.filled()))
                    .map_err(perr)?;
                if let Some(b) = border {
                    area.draw(&Rectangle::new(
                        [(x, y), (x + 22, y + 16)],
                        b.stroke_width(2),
                    ))
                    .map_err(perr)?;
                }
            }
            Swatch::Line(col, w, dashed) => {
                if *dashed {
                    area.draw(&DashedPathElement::new(
                        vec![(x, c), (x + 22, c)],
                        5,
                        3,
                        col.stroke_width(*w),
                    ))
                    .map_err(perr)?;
                } else {
                    area.draw(&PathElement::new(
                        vec![(x, c), (x + 22, c)],
                        col.stroke_width(*w),
                    ))
                    .map_err(perr)?;
                }
            }
            Swatch::Cross => {
                area.draw(&Cross::new((x + 11, c), 6, BLACK.stroke_width(2)))
                    .map_err(perr)?;
            }
            Swatch::Dot(col, filled) => {
                let style = if *filled {
                    col.filled()
                } else {
                    col.stroke_width(1)
                };
                area.draw(&Circle::new((x + 11, c), 4, style))
                    .map_err(perr)?;
            }
            Swatch::None => {}
        }
        let tx = if matches!(sw, Swatch::None) {
            x
        } else {
            x + 32
        };
        for (k, line) in text.lines().enumerate() {
            area.draw(&Text::new(
                line.to_string(),
                (tx, y + 1 + 18 * k as i32),
                font(14),
            ))
            .map_err(perr)?;
        }
        y += 18 * text.lines().count().max(1) as i32 + 10;
    }
    Ok(())
}

/// A chart over two state axes, in state coordinates.
type Chart<'b, DB> = ChartContext<'b, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The drawn part shared by both pictures: certified set, target set, equilibrium.
struct Frame<'a> {
    slice: Slice,
    names: Vec<&'a str>,
    equilibrium: (f64, f64),
    c1: Option<f64>,
    c2: Option<f64>,
    caption: &'a Caption,
    kind: LandscapeKind,
}

impl<'a> Frame<'a> {
    fn new(
        land: &Landscape,
        spec: &'a EnvSpec,
        caption: &'a Caption,
        opts: &PlotOptions,
    ) -> Result<Self> {
        opts.validate(spec)?;
        if land.grid.len() != spec.state_dim {
            bail!(
                "landscape of {} axes for {} with {} state axes",
                land.grid.len(),
                spec.id,
                spec.state_dim
            );
        }
        let slice = Slice::through(land, opts.axes, &spec.equilibrium)?;
        let [a, b] = opts.axes;
        Ok(Self {
            slice,
            names: spec.state_names.clone(),
            equilibrium: (spec.equilibrium[a], spec.equilibrium[b]),
            c1: land.c1,
            c2: land.c2,
            caption,
            kind: land.kind,
        })
    }

    fn any_certified(&self) -> bool {
        self.slice.certified.iter().any(|&c| c)
    }

    fn target_mask(&self) -> impl Fn(usize) -> bool + '_ {
        let c1 = self.c1.unwrap_or(f64::NEG_INFINITY);
        move |k| self.slice.certified[k] && self.slice.values[k] <= c1
    }

    fn chart<'b, DB: DrawingBackend>(
        &self,
        area: &'b DrawingArea<DB, Shift>,
    ) -> Result<Chart<'b, DB>> {
        let [(x0, x1), (y0, y1)] = self.slice.range;
        let mut chart = ChartBuilder::on(area)
            .margin(14)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(perr)?;
        let [a, b] = self.slice.axes;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(self.names.get(a).copied().unwrap_or("x"))
            .y_desc(self.names.get(b).copied().unwrap_or("y"))
            .label_style(font(14))
            .axis_desc_style(font(16))
            .x_labels(9)
            .y_labels(9)
            .draw()
            .map_err(perr)?;
        Ok(chart)
    }

    /// The certified set's outline, the target set's, and the equilibrium.
    fn draw_sets<DB: DrawingBackend>(&self, chart: &mut Chart<'_, DB>) -> Result<()> {
        if self.any_certified() {
            let cert = &self.slice.certified;
            for line in self.slice.outline(|k| cert[k]) {
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        line,
                        CERT_LINE.stroke_width(3),
                    )))
                    .map_err(perr)?;
            }
            for line in self.slice.outline(self.target_mask()) {
                chart
                    .draw_series(std::iter::once(DashedPathElement::new(
                        line,
                        5,
                        3,
                        CERT_LINE.stroke_width(2),
                    )))
                    .map_err(perr)?;
            }
        } else if let Some(c2) = self.c2 {
            // Not validated: show the level that was examined, dashed.
            for line in self.slice.contour(&self.slice.values, c2) {
                chart
                    .draw_series(std::iter::once(DashedPathElement::new(
                        line,
                        8,
                        5,
                        CERT_LINE.stroke_width(2),
                    )))
                    .map_err(perr)?;
            }
        }
        chart
            .draw_series(std::iter::once(Cross::new(
                self.equilibrium,
                7,
                BLACK.stroke_width(3),
            )))
            .map_err(perr)?;
        Ok(())
    }

    fn set_legend(&self) -> Vec<(Swatch, String)> {
        let mut rows = Vec::new();
        let fmt = |v: Option<f64>| v.map(|v| format!("{v:.4}")).unwrap_or_else(|| "–".into());
        if self.any_certified() {
            rows.push((
                Swatch::Fill(CERT_FILL, Some(CERT_LINE)),
                match self.kind {
                    LandscapeKind::Proof { extended: true, .. } => {
                        format!(
                            "certified set S ∪ R,\nS = {{V ≤ c2}}, c2 = {}",
                            fmt(self.c2)
                        )
                    }
                    _ => format!("certified set {{V ≤ c2}}\nc2 = {}", fmt(self.c2)),
                },
            ));
            if self
                .slice
                .certified
                .iter()
                .enumerate()
                .any(|(k, _)| self.target_mask()(k))
            {
                rows.push((
                    Swatch::Line(CERT_LINE, 2, true),
                    format!("target set {{V ≤ c1}}\nc1 = {}", fmt(self.c1)),
                ));
            }
        } else if self.c2.is_some() {
            rows.push((
                Swatch::Line(CERT_LINE, 2, true),
                format!("examined level V = {}\n(nothing certified)", fmt(self.c2)),
            ));
        } else {
            rows.push((Swatch::None, "no certified set".into()));
        }
        rows.push((Swatch::Cross, "equilibrium".into()));
        rows
    }

    /// The legend's note on where the drawn cells come from.
    fn cells_note(&self) -> String {
        let [nx, ny] = self.slice.n;
        match self.kind {
            LandscapeKind::Certified => format!("grid {nx} × {ny} cells"),
            LandscapeKind::Display { samples } => format!(
                "display grid {nx} × {ny} cells, for\nthe picture only: certified\nfrom {samples} uniform samples"
            ),
            LandscapeKind::Proof { boxes, extended } => format!(
                "display grid {nx} × {ny} cells;\nthe set is proven on {boxes} boxes\n(sound: the whole continuum){}",
                if extended {
                    ";\nR: cells proven to enter S"
                } else {
                    ""
                }
            ),
        }
    }

    fn title_lines(&self, what: &str) -> Vec<String> {
        let mut first = format!("{what} — {}", self.caption.title());
        if let Some(f) = self.slice.fixed_text(&self.names) {
            first.push_str(&format!(" ({f})"));
        }
        vec![first, self.caption.verdict_line()]
    }
}

struct LandscapeFigure<'a> {
    frame: Frame<'a>,
    levels: Vec<f64>,
}

impl Figure for LandscapeFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        let f = &self.frame;
        let s = &f.slice;
        let (plot, legend_area) = split(root, &f.title_lines("Lyapunov landscape"))?;
        let mut chart = f.chart(&plot)?;
        let [(x0, x1), (y0, y1)] = s.range;
        let holds = s.violating.iter().filter(|&&v| !v).count();
        let violating = s.values.len() - holds;
        if holds > 0 {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0, y0), (x1, y1)],
                    HOLDS.filled(),
                )))
                .map_err(perr)?;
        }
        // The certified set under the violations, so violations inside it stay red.
        chart
            .draw_series(
                s.cell_rects(|k| s.certified[k] && !s.violating[k])
                    .into_iter()
                    .map(|r| Rectangle::new(r, CERT_FILL.filled())),
            )
            .map_err(perr)?;
        chart
            .draw_series(
                s.cell_rects(|k| s.violating[k])
                    .into_iter()
                    .map(|r| Rectangle::new(r, VIOLATES.filled())),
            )
            .map_err(perr)?;
        for &level in &self.levels {
            for line in s.contour(&s.values, level) {
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        line,
                        LEVEL_LINE.stroke_width(1),
                    )))
                    .map_err(perr)?;
            }
        }
        f.draw_sets(&mut chart)?;

        let mut rows = Vec::new();
        let total = s.values.len();
        let pct = |c: usize| 100.0 * c as f64 / total as f64;
        if holds > 0 {
            rows.push((
                Swatch::Fill(HOLDS, None),
                format!(
                    "L V < −a·V holds (a = {})\n{holds} cells, {:.1}%",
                    f.caption.rate_a,
                    pct(holds)
                ),
            ));
        }
        if violating > 0 {
            rows.push((
                Swatch::Fill(VIOLATES, None),
                format!(
                    "L V ≥ −a·V: violation\n{violating} cells, {:.2}%",
                    pct(violating)
                ),
            ));
        }
        if !self.levels.is_empty() {
            let shown: Vec<String> = self
                .levels
                .chunks(3)
                .map(|c| {
                    c.iter()
                        .map(|l| format!("{l:.3}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                })
                .collect();
            rows.push((
                Swatch::Line(LEVEL_LINE, 1, false),
                format!("level sets of V at\n{}", shown.join(",\n")),
            ));
        }
        rows.extend(f.set_legend());
        rows.push((Swatch::None, f.cells_note()));
        legend(&legend_area, &rows)
    }
}

struct PhaseFigure<'a> {
    frame: Frame<'a>,
    trajectories: &'a [Trajectory],
    horizon: usize,
    dt: f64,
}

impl Figure for PhaseFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        let f = &self.frame;
        let s = &f.slice;
        let (plot, legend_area) = split(root, &f.title_lines("Closed-loop trajectories"))?;
        let mut chart = f.chart(&plot)?;
        chart
            .draw_series(
                s.cell_rects(|k| s.certified[k])
                    .into_iter()
                    .map(|r| Rectangle::new(r, CERT_FILL.filled())),
            )
            .map_err(perr)?;
        // Diverging trajectories on top: they are the ones to see.
        for converged in [true, false] {
            let col = if converged { CONVERGED } else { DIVERGED };
            for tr in self
                .trajectories
                .iter()
                .filter(|t| t.converged == converged)
            {
                for piece in &tr.pieces {
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            piece.clone(),
                            col.stroke_width(1),
                        )))
                        .map_err(perr)?;
                }
                chart
                    .draw_series(std::iter::once(Circle::new(
                        tr.start,
                        3,
                        col.stroke_width(1),
                    )))
                    .map_err(perr)?;
                // A trajectory that left the domain has no end inside the picture.
                let [(x0, x1), (y0, y1)] = s.range;
                if (x0..=x1).contains(&tr.end.0) && (y0..=y1).contains(&tr.end.1) {
                    chart
                        .draw_series(std::iter::once(Circle::new(tr.end, 3, col.filled())))
                        .map_err(perr)?;
                }
            }
        }
        f.draw_sets(&mut chart)?;

        let n = self.trajectories.len();
        let conv = self.trajectories.iter().filter(|t| t.converged).count();
        let mut rows = vec![
            (
                Swatch::Line(CONVERGED, 1, false),
                format!("converged: {conv} of {n}"),
            ),
            (
                Swatch::Line(DIVERGED, 1, false),
                format!("not converged: {} of {n}", n - conv),
            ),
            (Swatch::Dot(CONVERGED, false), "start".into()),
            (
                Swatch::Dot(CONVERGED, true),
                format!(
                    "after {} steps ({:.1} s)",
                    self.horizon,
                    self.horizon as f64 * self.dt
                ),
            ),
        ];
        rows.extend(f.set_legend());
        rows.push((Swatch::None, "policy mean, actions clipped".to_string()));
        if matches!(
            f.kind,
            LandscapeKind::Display { .. } | LandscapeKind::Proof { .. }
        ) {
            rows.push((Swatch::None, f.cells_note()));
        }
        legend(&legend_area, &rows)
    }
}

fn landscape_figure<'a>(
    land: &Landscape,
    spec: &'a EnvSpec,
    caption: &'a Caption,
    opts: &PlotOptions,
) -> Result<LandscapeFigure<'a>> {
    let frame = Frame::new(land, spec, caption, opts)?;
    let levels = contour_levels(&frame.slice.values, opts.contour_levels);
    Ok(LandscapeFigure { frame, levels })
}

/// The landscape picture (Fig. 1) as PNG bytes.
pub fn landscape_png(
    land: &Landscape,
    spec: &EnvSpec,
    caption: &Caption,
    opts: &PlotOptions,
) -> Result<Vec<u8>> {
    png(
        &landscape_figure(land, spec, caption, opts)?,
        opts.width,
        opts.height,
    )
}

/// The landscape picture (Fig. 1) as an SVG document.
pub fn landscape_svg(
    land: &Landscape,
    spec: &EnvSpec,
    caption: &Caption,
    opts: &PlotOptions,
) -> Result<String> {
    svg(
        &landscape_figure(land, spec, caption, opts)?,
        opts.width,
        opts.height,
    )
}

fn phase_figure<'a>(
    land: &Landscape,
    spec: &'a EnvSpec,
    trajectories: &'a [Trajectory],
    caption: &'a Caption,
    opts: &PlotOptions,
) -> Result<PhaseFigure<'a>> {
    Ok(PhaseFigure {
        frame: Frame::new(land, spec, caption, opts)?,
        trajectories,
        horizon: opts.horizon,
        dt: spec.dt,
    })
}

/// The phase-plane picture (Fig. 2) as PNG bytes, for trajectories from [`trajectories`].
pub fn phase_png(
    land: &Landscape,
    spec: &EnvSpec,
    trajectories: &[Trajectory],
    caption: &Caption,
    opts: &PlotOptions,
) -> Result<Vec<u8>> {
    png(
        &phase_figure(land, spec, trajectories, caption, opts)?,
        opts.width,
        opts.height,
    )
}

/// The phase-plane picture (Fig. 2) as an SVG document.
pub fn phase_svg(
    land: &Landscape,
    spec: &EnvSpec,
    trajectories: &[Trajectory],
    caption: &Caption,
    opts: &PlotOptions,
) -> Result<String> {
    svg(
        &phase_figure(land, spec, trajectories, caption, opts)?,
        opts.width,
        opts.height,
    )
}

/// The landscape picture of a certificate as (PNG, SVG), with default options: what the
/// certifier service writes and publishes after each certificate.
pub fn landscape_pictures(land: &Landscape, cert: &Certificate) -> Result<(Vec<u8>, String)> {
    let env = envs::make(&cert.env)?;
    let (opts, caption) = (PlotOptions::default(), Caption::of(cert));
    let fig = landscape_figure(land, env.spec(), &caption, &opts)?;
    Ok((
        png(&fig, opts.width, opts.height)?,
        svg(&fig, opts.width, opts.height)?,
    ))
}

/// A vehicle's trajectories against its reference path (the paper's Fig. 5, second
/// row): what `polyc eval --picture` draws for the car.
pub struct TrackingPicture {
    /// Title lines: the first is the headline.
    pub title: Vec<String>,
    /// The reference (the path's centre line), a polyline in metres.
    pub reference: Vec<(f64, f64)>,
    /// Per episode: its positions, and whether it passed the tracking test.
    pub trajectories: Vec<(Vec<(f64, f64)>, bool)>,
    /// The tracking test in words, for the legend.
    pub test: String,
    /// The axes' labels, horizontal first.
    pub axes: [String; 2],
    /// Both axes at the same scale (a map); else each fitted to the data.
    pub equal_scale: bool,
    /// The tested error against time, drawn below the map when given.
    pub error: Option<ErrorPanel>,
}

/// A tracking test's error against time, one curve per episode (same order and pass
/// flags as [`TrackingPicture::trajectories`]), with the tolerance band.
pub struct ErrorPanel {
    /// The error's name (units in the name), e.g. `lateral_error_m`.
    pub name: String,
    pub tolerance: f64,
    /// Seconds per step.
    pub dt: f64,
    /// Per episode: the error at the start and after each step.
    pub series: Vec<Vec<f64>>,
}

const PASSED: RGBColor = RGBColor(31, 85, 180);

impl Figure for TrackingPicture {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        let (plot, legend_area) = split(root, &self.title)?;
        let plot = match &self.error {
            Some(panel) => {
                let (_, h) = plot.dim_in_pixel();
                let (map, below) = plot.split_vertically(h * 3 / 5);
                self.draw_error_panel(&below, panel)?;
                map
            }
            None => plot,
        };
        let points = || {
            self.reference
                .iter()
                .chain(self.trajectories.iter().flat_map(|t| t.0.iter()))
                .filter(|p| p.0.is_finite() && p.1.is_finite())
        };
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for p in points() {
            (x0, x1, y0, y1) = (x0.min(p.0), x1.max(p.0), y0.min(p.1), y1.max(p.1));
        }
        if x0 > x1 {
            bail!("nothing to draw: no finite positions");
        }
        // Equal scales on both axes, so curves look like the road they are.
        let (w, h) = plot.dim_in_pixel();
        let aspect = (w.saturating_sub(80)).max(1) as f64 / (h.saturating_sub(60)).max(1) as f64;
        let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
        let (half_x, half_y) = if self.equal_scale {
            let half_y = (0.5 * (y1 - y0)).max(0.5 * (x1 - x0) / aspect).max(1.0) * 1.05;
            (half_y * aspect, half_y)
        } else {
            (
                (0.5 * (x1 - x0)).max(0.5) * 1.05,
                (0.5 * (y1 - y0)).max(0.5) * 1.05,
            )
        };
        let mut chart = ChartBuilder::on(&plot)
            .margin(14)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(cx - half_x..cx + half_x, cy - half_y..cy + half_y)
            .map_err(perr)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(self.axes[0].as_str())
            .y_desc(self.axes[1].as_str())
            .label_style(font(14))
            .axis_desc_style(font(16))
            .draw()
            .map_err(perr)?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                self.reference.clone(),
                BLACK.stroke_width(3),
            )))
            .map_err(perr)?;
        // Failed episodes last, on top: they are the ones to see.
        for passed in [true, false] {
            let col = if passed { PASSED } else { DIVERGED };
            for (t, _) in self.trajectories.iter().filter(|t| t.1 == passed) {
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        t.clone(),
                        col.stroke_width(1),
                    )))
                    .map_err(perr)?;
                if let Some(&start) = t.first() {
                    chart
                        .draw_series(std::iter::once(Circle::new(start, 3, col.filled())))
                        .map_err(perr)?;
                }
            }
        }
        let n = self.trajectories.len();
        let ok = self.trajectories.iter().filter(|t| t.1).count();
        let mut rows = vec![
            (Swatch::Line(BLACK, 3, false), "reference path".to_string()),
            (
                Swatch::Line(PASSED, 1, false),
                format!("passed: {ok} of {n}"),
            ),
            (
                Swatch::Line(DIVERGED, 1, false),
                format!("failed: {} of {n}", n - ok),
            ),
            (Swatch::Dot(PASSED, true), "start".into()),
        ];
        if let Some(panel) = &self.error {
            rows.push((
                Swatch::Line(BLACK, 1, false),
                format!("below: ±{} tolerance", panel.tolerance),
            ));
        }
        let mut line = String::from("test:");
        for word in self.test.split_whitespace() {
            if line.len() + word.len() > 30 {
                rows.push((Swatch::None, std::mem::take(&mut line)));
                line = word.to_string();
            } else {
                line.push(' ');
                line.push_str(word);
            }
        }
        rows.push((Swatch::None, line));
        rows.push((Swatch::None, "policy mean, actions clipped".into()));
        legend(&legend_area, &rows)
    }
}

impl TrackingPicture {
    /// The tested error against time, failed episodes on top, and the tolerance band.
    fn draw_error_panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        panel: &ErrorPanel,
    ) -> Result<()> {
        let finite = panel.series.iter().flatten().filter(|e| e.is_finite());
        let peak = finite.fold(panel.tolerance, |m, e| m.max(e.abs())) * 1.05;
        let steps = panel.series.iter().map(Vec::len).max().unwrap_or(1).max(2);
        let t_end = (steps - 1) as f64 * panel.dt;
        let mut chart = ChartBuilder::on(area)
            .margin(14)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..t_end, -peak..peak)
            .map_err(perr)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("time (s)")
            .y_desc(panel.name.as_str())
            .label_style(font(14))
            .axis_desc_style(font(16))
            .draw()
            .map_err(perr)?;
        for bound in [-panel.tolerance, panel.tolerance] {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(0.0, bound), (t_end, bound)],
                    BLACK.stroke_width(1),
                )))
                .map_err(perr)?;
        }
        for passed in [true, false] {
            let col = if passed { PASSED } else { DIVERGED };
            for (k, series) in panel.series.iter().enumerate() {
                if self.trajectories.get(k).is_none_or(|t| t.1 != passed) {
                    continue;
                }
                let points: Vec<(f64, f64)> = series
                    .iter()
                    .enumerate()
                    .filter(|(_, e)| e.is_finite())
                    .map(|(i, &e)| (i as f64 * panel.dt, e.clamp(-peak, peak)))
                    .collect();
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        points,
                        col.stroke_width(1),
                    )))
                    .map_err(perr)?;
            }
        }
        Ok(())
    }

    pub fn png(&self, width: u32, height: u32) -> Result<Vec<u8>> {
        png(self, width, height)
    }
    pub fn svg(&self, width: u32, height: u32) -> Result<String> {
        svg(self, width, height)
    }
}

/// Both pictures of one certificate, in both formats.
pub struct Pictures {
    pub landscape_png: Vec<u8>,
    pub landscape_svg: String,
    pub phase_png: Vec<u8>,
    pub phase_svg: String,
}

impl Pictures {
    /// Renders both pictures: the landscape from `land`, the trajectories of `policy`.
    pub fn render(
        env: &dyn Env,
        policy: &Policy,
        land: &Landscape,
        caption: &Caption,
        opts: &PlotOptions,
    ) -> Result<Self> {
        let spec = env.spec();
        let trajs = trajectories(env, policy, opts)?;
        Ok(Self {
            landscape_png: landscape_png(land, spec, caption, opts)?,
            landscape_svg: landscape_svg(land, spec, caption, opts)?,
            phase_png: phase_png(land, spec, &trajs, caption, opts)?,
            phase_svg: phase_svg(land, spec, &trajs, caption, opts)?,
        })
    }

    /// Writes `landscape.png`, `landscape.svg`, `phase.png`, `phase.svg` into `dir`
    /// (created if missing), each temp-then-rename; returns the paths.
    pub fn write_to(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        let files: [(&str, &[u8]); 4] = [
            ("landscape.png", &self.landscape_png),
            ("landscape.svg", self.landscape_svg.as_bytes()),
            ("phase.png", &self.phase_png),
            ("phase.svg", self.phase_svg.as_bytes()),
        ];
        let mut paths = Vec::new();
        for (name, bytes) in files {
            let p = dir.join(name);
            runfiles::write_atomic(&p, bytes)?;
            paths.push(p);
        }
        Ok(paths)
    }
}

/// Certifies `ckpt` with `candidate` (`critic` or `lqr`) and renders its pictures.
pub fn checkpoint_pictures(
    ckpt: &proto::Checkpoint,
    cfg: &crate::config::CertifyConfig,
    candidate: &str,
    opts: &PlotOptions,
) -> Result<(Certificate, Landscape, Pictures)> {
    let env = cfg.certification_env(&ckpt.env)?;
    opts.validate(env.spec())?;
    let (cert, land) = crate::checkpoint::certify_checkpoint_with(ckpt, cfg, candidate)?;
    let pics = checkpoint_pictures_of(ckpt, &cert, &land, opts)?;
    Ok((cert, land, pics))
}

/// The pictures of a certificate of `ckpt` already made, with its landscape.
pub fn checkpoint_pictures_of(
    ckpt: &proto::Checkpoint,
    cert: &Certificate,
    land: &Landscape,
    opts: &PlotOptions,
) -> Result<Pictures> {
    // The certificate's environment, which is the checkpoint's or a sub-system of it.
    let env = envs::make(&cert.env)?;
    let policy = runfiles::policy_from_checkpoint(ckpt)?;
    Pictures::render(env.as_ref(), &policy, land, &Caption::of(cert), opts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_merge_into_rectangles() {
        // A 3×3 block at (1..4, 2..5) in a 6×6 mask, plus one lone cell.
        let n = [6, 6];
        let mask = |k: usize| {
            let (i, j) = (k / 6, k % 6);
            ((1..4).contains(&i) && (2..5).contains(&j)) || (i, j) == (5, 0)
        };
        let mut r = runs_to_rects(n, mask);
        r.sort();
        assert_eq!(r, vec![(1, 4, 2, 5), (5, 6, 0, 1)]);
    }

    #[test]
    fn contour_of_a_cone_is_one_closed_circle() {
        let n = 41;
        let xs: Vec<f64> = (0..n)
            .map(|i| -1.0 + 2.0 * i as f64 / (n - 1) as f64)
            .collect();
        let field: Vec<f64> = (0..n * n)
            .map(|k| (xs[k / n].powi(2) + xs[k % n].powi(2)).sqrt())
            .collect();
        let lines = contour(&field, [n, n], &xs, &xs, 0.5);
        assert_eq!(lines.len(), 1, "{lines:?}");
        let l = &lines[0];
        assert!(l.len() > 20);
        assert_eq!(l.first(), l.last(), "a closed loop ends where it starts");
        for &(x, y) in l {
            let r = (x * x + y * y).sqrt();
            assert!((r - 0.5).abs() < 0.01, "point ({x}, {y}) at radius {r}");
        }
    }

    #[test]
    fn contour_through_the_border_is_open() {
        let n = 11;
        let xs: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let field: Vec<f64> = (0..n * n).map(|k| (k / n) as f64).collect(); // = x
        let lines = contour(&field, [n, n], &xs, &xs, 4.5);
        assert_eq!(lines.len(), 1);
        assert!(lines[0].iter().all(|p| (p.0 - 4.5).abs() < 1e-12));
        assert_eq!(lines[0].len(), n);
    }
}

/// A bitmap backend whose text is laid out properly. plotters' own ab_glyph text
/// drops each glyph's side bearing (narrow letters drift left: "cl" reads as "d"), so
/// raster text is drawn here: glyphs at their advance + kerning + bearing, anti-aliased,
/// with plotters' anchors and rotations.
mod typeset {
    use ab_glyph::{point, Font, FontRef, PxScale, ScaleFont};
    use plotters::prelude::*;
    use plotters_backend::text_anchor::{HPos, VPos};
    use plotters_backend::{
        BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingErrorKind,
    };

    type Coverage = (i32, i32, f32);

    pub struct Typeset<B> {
        pub inner: B,
        font: FontRef<'static>,
    }

    impl<B> Typeset<B> {
        pub fn new(inner: B) -> Self {
            Self {
                inner,
                font: FontRef::try_from_slice(super::FONT).expect("the embedded font parses"),
            }
        }

        /// Glyph coverage `(x, y, coverage)` in layout coordinates (origin top-left,
        /// baseline at the ascent), and the layout's (width, height).
        fn layout(&self, text: &str, size: f64) -> (Vec<Coverage>, (i32, i32)) {
            let font = self.font.as_scaled(PxScale::from(size as f32));
            let ascent = font.ascent();
            let mut pen = 0.0f32;
            let mut prev = None;
            let mut cov = Vec::new();
            for c in text.chars() {
                let id = font.glyph_id(c);
                if let Some(p) = prev {
                    pen += font.kern(p, id);
                }
                let glyph = id.with_scale_and_position(font.scale(), point(pen, ascent));
                if let Some(outline) = font.outline_glyph(glyph) {
                    let b = outline.px_bounds();
                    outline.draw(|x, y, c| {
                        if c > 0.0 {
                            cov.push((
                                b.min.x as i32 + x as i32,
                                b.min.y as i32 + y as i32,
                                c.min(1.0),
                            ));
                        }
                    });
                }
                pen += font.h_advance(id);
                prev = Some(id);
            }
            let h = (font.ascent() - font.descent()).ceil() as i32;
            (cov, (pen.ceil() as i32, h))
        }
    }

    impl<B: DrawingBackend> DrawingBackend for Typeset<B> {
        type ErrorType = B::ErrorType;
        fn get_size(&self) -> (u32, u32) {
            self.inner.get_size()
        }
        fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.ensure_prepared()
        }
        fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.present()
        }
        fn draw_pixel(
            &mut self,
            p: BackendCoord,
            c: BackendColor,
        ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.draw_pixel(p, c)
        }
        fn draw_line<S: BackendStyle>(
            &mut self,
            a: BackendCoord,
            b: BackendCoord,
            s: &S,
        ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.draw_line(a, b, s)
        }
        fn draw_rect<S: BackendStyle>(
            &mut self,
            a: BackendCoord,
            b: BackendCoord,
            s: &S,
            fill: bool,
        ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.draw_rect(a, b, s, fill)
        }
        fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
            &mut self,
            path: I,
            s: &S,
        ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.draw_path(path, s)
        }
        fn draw_circle<S: BackendStyle>(
            &mut self,
            c: BackendCoord,
            r: u32,
            s: &S,
            fill: bool,
        ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.draw_circle(c, r, s, fill)
        }
        fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
            &mut self,
            vert: I,
            s: &S,
        ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.fill_polygon(vert, s)
        }
        fn blit_bitmap(
            &mut self,
            pos: BackendCoord,
            size: (u32, u32),
            src: &[u8],
        ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            self.inner.blit_bitmap(pos, size, src)
        }
        fn estimate_text_size<T: BackendTextStyle>(
            &self,
            text: &str,
            style: &T,
        ) -> Result<(u32, u32), DrawingErrorKind<Self::ErrorType>> {
            let (_, (w, h)) = self.layout(text, style.size());
            Ok((w.max(0) as u32, h.max(0) as u32))
        }
        fn draw_text<T: BackendTextStyle>(
            &mut self,
            text: &str,
            style: &T,
            pos: BackendCoord,
        ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
            let color = style.color();
            if color.alpha == 0.0 {
                return Ok(());
            }
            let (cov, (w, h)) = self.layout(text, style.size());
            let anchor = style.anchor();
            let dx = match anchor.h_pos {
                HPos::Left => 0,
                HPos::Right => -w,
                HPos::Center => -w / 2,
            };
            let dy = match anchor.v_pos {
                VPos::Top => 0,
                VPos::Center => -h / 2,
                VPos::Bottom => -h,
            };
            let trans = style.transform();
            for (x, y, c) in cov {
                let (x, y) = trans.transform(x + dx, y + dy);
                self.inner.draw_pixel(
                    (pos.0 + x, pos.1 + y),
                    BackendColor {
                        alpha: color.alpha * c as f64,
                        rgb: color.rgb,
                    },
                )?;
            }
            Ok(())
        }
    }
}
