//! A certificate's per-cell picture of V: values, Lie derivatives, violation and
//! certified flags on a grid over the domain, for pictures, CSV and tests.

use crate::cells::Grid;

/// Per-cell results, kept for pictures and tests.
#[derive(Clone, Debug)]
pub struct Landscape {
    pub grid: Vec<usize>,
    pub domain: Vec<(f64, f64)>,
    pub values: Vec<f64>,
    pub lie: Vec<f64>,
    pub violating: Vec<bool>,
    /// Cells of the certified set {V ≤ c2} (equilibrium's component).
    pub certified: Vec<bool>,
    pub c1: Option<f64>,
    pub c2: Option<f64>,
    /// Whether these cells are what the certificate was computed from.
    pub kind: LandscapeKind,
}

/// What a landscape's cells are.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LandscapeKind {
    /// The cells the grid method checked: the certificate rests on exactly these.
    #[default]
    Certified,
    /// V and L V evaluated on a grid only to draw and export them; the certificate was
    /// computed from `samples` uniform samples (the sampling method), and a cell's
    /// `certified` flag only says V < c2 at its centre.
    Display { samples: u64 },
    /// Sound mode: V and L V at display cell centres (deployed arithmetic, for the
    /// picture only); a cell is `certified` when its centre lies in a box the proof
    /// covers, out of `boxes` boxes of the paving; with `extended`, the set is S ∪ R,
    /// R the cells proven to enter S (the backward-reachability extension).
    Proof { boxes: u64, extended: bool },
}

impl Landscape {
    /// A coarse text picture of a 2-D landscape (first axis across, second axis up):
    /// `o` certified and decreasing, `O` certified but violating, `#` violating,
    /// `.` decreasing. Higher dimensions are not drawn.
    pub fn ascii(&self, width: usize, height: usize) -> String {
        if self.grid.len() != 2 {
            return String::from("(text picture only for 2-D domains)\n");
        }
        if let Err(e) = self.check() {
            return format!("(no text picture: {e})\n");
        }
        let (nx, ny) = (self.grid[0], self.grid[1]);
        let mut out = String::new();
        for r in (0..height).rev() {
            for c in 0..width {
                let i = (c * nx / width).min(nx - 1);
                let j = (r * ny / height).min(ny - 1);
                let k = i * ny + j;
                out.push(match (self.certified[k], self.violating[k]) {
                    (true, false) => 'o',
                    (true, true) => 'O',
                    (false, true) => '#',
                    (false, false) => '.',
                });
            }
            out.push('\n');
        }
        out
    }

    /// [`Landscape::write_csv`] into the file at `path`, written whole (temp, rename).
    pub fn write_csv_file(&self, path: &std::path::Path) -> anyhow::Result<()> {
        let mut bytes = Vec::new();
        self.write_csv(&mut bytes)
            .map_err(anyhow::Error::from)
            .and_then(|()| runfiles::write_atomic(path, &bytes))
            .map_err(|e| e.context(format!("writing {}", path.display())))
    }

    /// The landscape as CSV: one row per cell centre.
    pub fn write_csv(&self, w: &mut dyn std::io::Write) -> std::io::Result<()> {
        self.check()
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))?;
        let grid = Grid::new(&self.domain, &self.grid);
        let d = self.grid.len();
        let mut x = vec![0.0; d];
        let names: Vec<String> = (0..d).map(|k| format!("x{k}")).collect();
        writeln!(w, "{},V,LV,violating,certified", names.join(","))?;
        for i in 0..grid.total {
            grid.centre(i, &mut x);
            let xs: Vec<String> = x.iter().map(|v| format!("{v:.6}")).collect();
            writeln!(
                w,
                "{},{},{},{},{}",
                xs.join(","),
                self.values[i],
                self.lie[i],
                self.violating[i] as u8,
                self.certified[i] as u8
            )?;
        }
        Ok(())
    }

    /// Whether the per-cell vectors match the grid, one entry per cell, and the domain
    /// has one interval per grid axis.
    pub fn check(&self) -> Result<(), String> {
        let total: usize = self.grid.iter().product();
        let d = self.grid.len();
        if d == 0
            || self.domain.len() != d
            || [
                self.values.len(),
                self.lie.len(),
                self.violating.len(),
                self.certified.len(),
            ]
            .iter()
            .any(|&l| l != total)
        {
            return Err(format!(
                "landscape is inconsistent: grid {:?} ({total} cells), {} domain axes, {} values, {} Lie derivatives, {} violation flags, {} certified flags",
                self.grid,
                self.domain.len(),
                self.values.len(),
                self.lie.len(),
                self.violating.len(),
                self.certified.len()
            ));
        }
        Ok(())
    }
}
