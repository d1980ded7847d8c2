//! Topology of the certified set, a union of closed leaves of the paving: its connected
//! components, its holes (components of the complement that touch no face of the
//! domain), whether a component circles a periodic axis, and for 2-D domains the Euler
//! characteristic χ = Σ over components (1, or 0 when it circles the cylinder) − holes.
//!
//! Closed boxes that share only a corner are connected; the complement is open, so two
//! of its leaves connect only through a shared face of positive measure.

use super::paving::{Cells, Geometry, Index};

#[derive(Clone, Debug)]
pub struct Topology {
    pub components: u64,
    pub holes: u64,
    pub euler_characteristic: Option<i64>,
    pub wraps_around: bool,
}

/// Per axis: the seam crossing from `a` to `b` (+1 up across the period, −1 down, 0 none)
/// and the overlap length in cells, or None when the closed boxes do not meet.
fn contact(geo: &Geometry, a: &Cells, b: &Cells, k: usize) -> Option<(i64, i64)> {
    let direct = a.lo[k] <= b.hi[k] && b.lo[k] <= a.hi[k];
    if direct {
        let len = a.hi[k].min(b.hi[k]) as i64 - a.lo[k].max(b.lo[k]) as i64;
        return Some((0, len));
    }
    if geo.periodic[k] {
        if a.hi[k] == geo.n && b.lo[k] == 0 {
            return Some((1, 0));
        }
        if b.hi[k] == geo.n && a.lo[k] == 0 {
            return Some((-1, 0));
        }
    }
    None
}

/// Components of `members` (indices into `leaves`) under closed contact (`faces`
/// false) or face contact (`faces` true); for each, whether it touches a non-periodic
/// face of the domain and whether it winds around a periodic axis.
fn components(geo: &Geometry, leaves: &[Cells], member: &[bool], faces: bool) -> Vec<(bool, bool)> {
    let d = geo.d;
    let index = Index::build(geo, leaves);
    let mut offset: Vec<Option<Vec<i64>>> = vec![None; leaves.len()];
    let mut out = Vec::new();
    for start in 0..leaves.len() {
        if !member[start] || offset[start].is_some() {
            continue;
        }
        let mut touches_face = false;
        let mut winds = false;
        offset[start] = Some(vec![0; d]);
        let mut stack = vec![start];
        while let Some(i) = stack.pop() {
            let c = leaves[i];
            if (0..d).any(|k| !geo.periodic[k] && (c.lo[k] == 0 || c.hi[k] == geo.n)) {
                touches_face = true;
            }
            let here = offset[i].clone().expect("visited");
            let ranges: Vec<(i64, i64)> = (0..d)
                .map(|k| (c.lo[k] as i64 - 1, c.hi[k] as i64))
                .collect();
            let mut next = Vec::new();
            index.visit(geo, &ranges, |j| {
                let j = j as usize;
                if j == i || !member[j] {
                    return;
                }
                let mut shift = vec![0i64; d];
                let mut thin = 0;
                for k in 0..d {
                    match contact(geo, &c, &leaves[j], k) {
                        None => return,
                        Some((s, len)) => {
                            shift[k] = s;
                            if len == 0 {
                                thin += 1;
                            }
                        }
                    }
                }
                if faces && thin > 1 {
                    return;
                }
                next.push((j, shift));
            });
            for (j, shift) in next {
                let o: Vec<i64> = (0..d).map(|k| here[k] + shift[k]).collect();
                match &offset[j] {
                    None => {
                        offset[j] = Some(o);
                        stack.push(j);
                    }
                    Some(prev) if *prev != o => winds = true,
                    Some(_) => {}
                }
            }
        }
        out.push((touches_face, winds));
    }
    out
}

/// The topology of the union of the leaves flagged in `certified`.
pub fn topology(geo: &Geometry, leaves: &[Cells], certified: &[bool]) -> Topology {
    let set = components(geo, leaves, certified, false);
    let complement: Vec<bool> = certified.iter().map(|c| !c).collect();
    let rest = components(geo, leaves, &complement, true);
    let holes = rest.iter().filter(|(face, _)| !face).count() as u64;
    let wraps = set.iter().filter(|(_, w)| *w).count() as i64;
    let components = set.len() as u64;
    Topology {
        components,
        holes,
        euler_characteristic: (geo.d == 2).then(|| components as i64 - wraps - holes as i64),
        wraps_around: wraps > 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use envs::interval::MAX_DIM;

    fn cells(lo: [u32; 2], hi: [u32; 2]) -> Cells {
        let mut c = Cells {
            lo: [0; MAX_DIM],
            hi: [0; MAX_DIM],
        };
        c.lo[..2].copy_from_slice(&lo);
        c.hi[..2].copy_from_slice(&hi);
        c
    }

    /// A 16 × 16 paving of unit leaves; `set` marks the certified ones.
    fn paving(set: impl Fn(u32, u32) -> bool) -> (Vec<Cells>, Vec<bool>) {
        let mut leaves = Vec::new();
        let mut flags = Vec::new();
        for i in 0..16 {
            for j in 0..16 {
                leaves.push(cells([i, j], [i + 1, j + 1]));
                flags.push(set(i, j));
            }
        }
        (leaves, flags)
    }

    #[test]
    fn disc_ring_and_band_on_a_cylinder() {
        let geo = Geometry::new(&[(-1.0, 1.0), (-1.0, 1.0)], &[true, false], 4);
        let (l, f) = paving(|i, j| (2..6).contains(&i) && (2..6).contains(&j));
        let t = topology(&geo, &l, &f);
        assert_eq!(
            (t.components, t.holes, t.euler_characteristic),
            (1, 0, Some(1))
        );
        assert!(!t.wraps_around);
        // A square ring around one free cell.
        let (l, f) =
            paving(|i, j| (2..5).contains(&i) && (2..5).contains(&j) && !(i == 3 && j == 3));
        let t = topology(&geo, &l, &f);
        assert_eq!(
            (t.components, t.holes, t.euler_characteristic),
            (1, 1, Some(0))
        );
        // A band around the cylinder: no hole, χ = 0, wraps.
        let (l, f) = paving(|_, j| (5..9).contains(&j));
        let t = topology(&geo, &l, &f);
        assert_eq!(
            (t.components, t.holes, t.euler_characteristic),
            (1, 0, Some(0))
        );
        assert!(t.wraps_around);
        // Two blobs touching at a corner are one component; a free cell whose only
        // contact with the outside is a corner is a hole.
        let (l, f) = paving(|i, j| (i, j) == (1, 1) || (i, j) == (2, 2));
        assert_eq!(topology(&geo, &l, &f).components, 1);
    }
}
