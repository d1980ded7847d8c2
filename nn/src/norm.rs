//! Running observation normaliser.

use crate::Mat;

/// Running mean and variance of observations, merged batch by batch (Chan et al.'s
/// parallel update, as in Stable-Baselines3's `RunningMeanStd`). Applied as
/// `clip((o − mean)/√(var + 1e-8), ±clip)`.
#[derive(Clone, Debug, PartialEq)]
pub struct RunningNorm {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
    pub clip: f32,
    /// When false, [`RunningNorm::apply`] is the identity (normalisation switched off).
    pub enabled: bool,
}

impl RunningNorm {
    pub fn new(dim: usize, clip: f32, enabled: bool) -> Self {
        Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
            clip,
            enabled,
        }
    }
    pub fn dim(&self) -> usize {
        self.mean.len()
    }
    /// Merges the statistics of `obs` (`dim × n`, one observation per column).
    pub fn update(&mut self, obs: &Mat) {
        let n = obs.ncols();
        if n == 0 || !self.enabled {
            return;
        }
        for d in 0..self.dim() {
            let row = obs.row(d);
            let bm = row.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
            let bv = row.iter().map(|&x| (x as f64 - bm).powi(2)).sum::<f64>() / n as f64;
            let tot = self.count + n as f64;
            let delta = bm - self.mean[d];
            let m2 = self.var[d] * self.count
                + bv * n as f64
                + delta * delta * self.count * n as f64 / tot;
            self.mean[d] += delta * n as f64 / tot;
            self.var[d] = m2 / tot;
        }
        self.count += n as f64;
    }
    /// Normalises `obs` in place (`dim × n`).
    pub fn apply(&self, obs: &mut Mat) {
        if !self.enabled {
            return;
        }
        let scale: Vec<f32> = self
            .var
            .iter()
            .map(|v| (1.0 / (v + 1e-8).sqrt()) as f32)
            .collect();
        let mean: Vec<f32> = self.mean.iter().map(|&m| m as f32).collect();
        let dim = self.dim();
        for col in obs.as_mut_slice().chunks_exact_mut(dim) {
            for d in 0..dim {
                col[d] = ((col[d] - mean[d]) * scale[d]).clamp(-self.clip, self.clip);
            }
        }
    }
    /// A normalised copy of `obs`.
    pub fn normalized(&self, obs: &Mat) -> Mat {
        let mut o = obs.clone();
        self.apply(&mut o);
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merged_statistics_match_direct_ones() {
        let data: Vec<f32> = (0..300)
            .map(|i| ((i * 37) % 101) as f32 * 0.1 - 3.0)
            .collect();
        let all = Mat::from_column_slice(3, 100, &data);
        let mut n = RunningNorm::new(3, 10.0, true);
        n.update(&all.columns(0, 40).into_owned());
        n.update(&all.columns(40, 60).into_owned());
        for d in 0..3 {
            let row: Vec<f64> = all.row(d).iter().map(|&x| x as f64).collect();
            let m = row.iter().sum::<f64>() / 100.0;
            let v = row.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 100.0;
            assert!((n.mean[d] - m).abs() < 1e-3, "{} vs {m}", n.mean[d]);
            assert!((n.var[d] - v).abs() < 1e-2 * v.max(1.0));
        }
    }

    #[test]
    fn disabled_is_identity() {
        let mut n = RunningNorm::new(2, 5.0, false);
        let o = Mat::from_column_slice(2, 2, &[1.0, 20.0, -3.0, 4.0]);
        n.update(&o);
        assert_eq!(n.normalized(&o), o);
    }
}
