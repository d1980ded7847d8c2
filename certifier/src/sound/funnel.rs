//! Stage 3a: the funnel into E, where V itself cannot be proven to decrease.
//!
//! A learned critic's minimum need not sit at the closed loop's fixed point x* (on the
//! car it lies 1 cm away). Then next to E, V's gradient at x* does not vanish, the
//! decrease margin of W shrinks like the square of the distance to x* while the
//! enclosure's excess shrinks only like a box's width, and the boxes the level search
//! needs there shrink like the square of the distance: the box budget runs out next to
//! E. The closed loop itself contracts there, though, and that needs boxes only in
//! proportion to their distance. So near E a leaf may instead be proven to *fall into
//! E*: the interval enclosure of F over the whole leaf lies in E, or meets only leaves
//! inside E and funnel leaves accepted before it. Accepting in that order (a backward
//! breadth-first search with one counter per leaf, as the extension R does on its grid)
//! gives each funnel leaf a rank: every trajectory from it is in E after at most that
//! many steps, through funnel leaves only. A leaf whose enclosure meets itself (a fixed
//! point, a cycle, a step shorter than the excess) is never accepted, nor is any leaf
//! that can reach one.
//!
//! A box must move by more than its own width in one step (else its enclosure meets
//! itself), so along a slow mode the funnel needs boxes a small fraction of their
//! distance to x*: the car's lateral mode closes 3 % of the distance a step, and within
//! 1.2 cm of x* that is less than the paving's smallest box in d_e (see README).
//!
//! Only leaves of the component on which V ≤ c2 is proven are eligible, so the funnel
//! lies in S and S stays forward invariant; the level search treats funnel leaves as
//! proven. Nothing here uses V's decrease, and nothing is sampled.

use super::local::Ellipsoid;
use super::paving::{BoxBounds, Cells, Geometry, Index};

/// How far from E the funnel looks: leaves inside E's bounding box scaled by this
/// factor about its centre. Farther out V's decrease margin has grown to what the
/// paving's boxes resolve, and the funnel's successor lists would only cost time.
pub const FUNNEL_REACH: f64 = 8.0;

/// Within E's bounding box scaled by this factor, the level search cuts every box that
/// is not in the funnel yet (while some box near E is undecided): the funnel's boxes
/// must be a fraction of E's size there, whether or not V's decrease is proven on them.
pub const FUNNEL_REFINE: f64 = 2.0;

/// E's bounding box scaled by `factor` about its centre ([`FUNNEL_REACH`]: the region
/// the funnel's leaves must lie in).
pub fn region(e: &Ellipsoid, factor: f64) -> (Vec<f64>, Vec<f64>) {
    e.box_lo
        .iter()
        .zip(&e.box_hi)
        .map(|(&lo, &hi)| {
            let (c, h) = (0.5 * (lo + hi), 0.5 * (hi - lo));
            (c - factor * h, c + factor * h)
        })
        .unzip()
}

/// Funnel ranks of the leaves: 0 for a leaf not in the funnel, r ≥ 1 for one from
/// which every trajectory is in E after at most r steps. `in_e[i]`: leaf i lies in E.
/// `eligible(i)`: leaf i is in the component and V ≤ c2 is proven on it. `faces[k]`:
/// F may leave D across axis k's faces, so an enclosure past them is not accepted.
#[allow(clippy::too_many_arguments)]
pub fn ranks(
    geo: &Geometry,
    leaves: &[Cells],
    bounds: &[BoxBounds],
    in_e: &[bool],
    eligible: &dyn Fn(usize) -> bool,
    index: &Index,
    e: &Ellipsoid,
    faces: &[bool],
    domain: &[(f64, f64)],
) -> Vec<u32> {
    let d = geo.d;
    let (rlo, rhi) = region(e, FUNNEL_REACH);
    let mut slot = vec![u32::MAX; leaves.len()];
    let candidates: Vec<usize> = (0..leaves.len())
        .filter(|&i| {
            if in_e[i] || !eligible(i) {
                return false;
            }
            let (lo, hi) = geo.real(&leaves[i]);
            (0..d).all(|k| rlo[k] <= lo[k] && hi[k] <= rhi[k])
        })
        .collect();
    let mut ranks = vec![0u32; leaves.len()];
    if candidates.is_empty() {
        return ranks;
    }
    for (n, &i) in candidates.iter().enumerate() {
        slot[i] = n as u32;
    }
    // Successors (candidates the enclosure of F meets), or hopeless.
    let nc = candidates.len();
    let mut succ_start = vec![0u32; nc + 1];
    let mut succ: Vec<u32> = Vec::new();
    let mut hopeless = vec![false; nc];
    for (n, &i) in candidates.iter().enumerate() {
        let f = &bounds[i].f;
        let inside_d = (0..d).all(|k| {
            f[k].lo <= f[k].hi && (!faces[k] || domain[k].0 <= f[k].lo && f[k].hi <= domain[k].1)
        });
        if !inside_d {
            hopeless[n] = true;
        } else {
            let lo: Vec<f64> = (0..d).map(|k| f[k].lo).collect();
            let hi: Vec<f64> = (0..d).map(|k| f[k].hi).collect();
            if !e.contains_box(&lo, &hi) {
                let ranges: Vec<(i64, i64)> = (0..d).map(|k| geo.cell_range(k, f[k])).collect();
                let start = succ.len();
                let mut bad = false;
                index.visit(geo, &ranges, |j| {
                    let j = j as usize;
                    if in_e[j] {
                        return;
                    }
                    match slot[j] {
                        u32::MAX => bad = true,
                        s => succ.push(s),
                    }
                });
                if bad {
                    succ.truncate(start);
                    hopeless[n] = true;
                }
            }
        }
        succ_start[n + 1] = succ.len() as u32;
    }
    // The backward search from the leaves that land in E directly.
    let rank = super::reach::backward_ranks(&succ_start, &mut succ, &hopeless);
    for (n, &i) in candidates.iter().enumerate() {
        ranks[i] = rank[n];
    }
    ranks
}

#[cfg(test)]
mod tests {
    use super::*;
    use envs::interval::{Iv, MAX_DIM};
    use nalgebra::DMatrix;

    /// On a uniform 16 × 16 paving of [−1, 1]², with F(x) = x/2 enclosed exactly and E
    /// the disc of radius 0.2: the leaves within the funnel's region fall into E with
    /// ranks that grow outward, a leaf that is not eligible cuts off the leaves that
    /// map into it, and a leaf whose enclosure meets itself (a fixed point) is never
    /// accepted.
    #[test]
    fn the_funnel_ranks_leaves_by_the_steps_they_need_and_refuses_what_it_cannot_prove() {
        // 256 units per axis (the index's one-unit margin is then a sixteenth of a leaf).
        let geo = Geometry::new(&[(-1.0, 1.0), (-1.0, 1.0)], &[false, false], 8);
        let mut leaves = Vec::new();
        for i in 0..16u32 {
            for j in 0..16u32 {
                let mut c = Cells {
                    lo: [0; MAX_DIM],
                    hi: [0; MAX_DIM],
                };
                c.lo[..2].copy_from_slice(&[16 * i, 16 * j]);
                c.hi[..2].copy_from_slice(&[16 * i + 16, 16 * j + 16]);
                leaves.push(c);
            }
        }
        let halve = |lo: &[f64], hi: &[f64]| -> [Iv; MAX_DIM] {
            let mut f = [Iv::ZERO; MAX_DIM];
            for k in 0..2 {
                f[k] = Iv::new(0.5 * lo[k], 0.5 * hi[k]);
            }
            f
        };
        let mut bounds: Vec<BoxBounds> = leaves
            .iter()
            .map(|c| {
                let (lo, hi) = geo.real(c);
                BoxBounds {
                    v: Iv::new(0.0, 1.0),
                    g_hi: 1.0,
                    g_centre_lo: 0.0,
                    v_centre: 0.5,
                    f: halve(&lo, &hi),
                    split: 0,
                }
            })
            .collect();
        let e = Ellipsoid {
            centre: vec![0.0, 0.0],
            r: DMatrix::identity(2, 2),
            radius: 0.2,
            contraction: 0.5,
            ultimate_radius: 0.0,
            box_lo: vec![-0.2, -0.2],
            box_hi: vec![0.2, 0.2],
            v: Iv::new(0.0, 0.1),
        };
        let in_e: Vec<bool> = leaves
            .iter()
            .map(|c| {
                let (lo, hi) = geo.real(c);
                e.contains_box(&lo, &hi)
            })
            .collect();
        let index = Index::build(&geo, &leaves);
        let leaf_at = |x: f64, y: f64| {
            leaves
                .iter()
                .position(|c| {
                    let (lo, hi) = geo.real(c);
                    lo[0] <= x && x < hi[0] && lo[1] <= y && y < hi[1]
                })
                .unwrap()
        };
        let all = |_: usize| true;
        let faces = [true, true];
        let domain = [(-1.0, 1.0), (-1.0, 1.0)];
        let r = ranks(
            &geo, &leaves, &bounds, &in_e, &all, &index, &e, &faces, &domain,
        );
        // The four leaves at the origin lie in E and are not funnel leaves; the ring
        // around them lands in E in one step, the next ring in two.
        assert!(in_e[leaf_at(0.05, 0.05)] && !in_e[leaf_at(0.2, 0.05)]);
        assert_eq!(r[leaf_at(0.05, 0.05)], 0);
        assert_eq!(r[leaf_at(0.2, 0.05)], 1);
        assert_eq!(r[leaf_at(0.3, 0.05)], 1);
        assert_eq!(r[leaf_at(0.55, 0.05)], 2);
        assert_eq!(r[leaf_at(0.55, 0.55)], 3);
        // Beyond the region (8 × E's box, ±1.6, all of D here) nothing is cut off.
        assert!(r[leaf_at(0.95, 0.95)] > 0);

        // A leaf that is not eligible (not wholly in S) is never in the funnel, and
        // neither is a leaf whose enclosure meets it.
        let banned = leaf_at(0.3, 0.3);
        let not_banned = |i: usize| i != banned;
        let r = ranks(
            &geo,
            &leaves,
            &bounds,
            &in_e,
            &not_banned,
            &index,
            &e,
            &faces,
            &domain,
        );
        assert_eq!(r[banned], 0);
        assert_eq!(
            r[leaf_at(0.6, 0.6)],
            0,
            "its image [0.25, 0.3125]² meets the banned leaf"
        );
        assert_eq!(r[leaf_at(0.2, 0.05)], 1);

        // A fixed point: the leaf's enclosure is the leaf itself.
        let fixed = leaf_at(0.55, 0.05);
        let (lo, hi) = geo.real(&leaves[fixed]);
        for k in 0..2 {
            bounds[fixed].f[k] = Iv::new(lo[k], hi[k]);
        }
        let r = ranks(
            &geo, &leaves, &bounds, &in_e, &all, &index, &e, &faces, &domain,
        );
        assert_eq!(r[fixed], 0);
        assert_eq!(r[leaf_at(0.2, 0.05)], 1);
    }
}
