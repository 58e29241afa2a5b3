//! A uniform grid over the world for "what is near this point" queries on road
//! segments and props; the renderer asks it once per ground sample.

/// Items of type `T` bucketed into square cells.
#[derive(Debug, Clone)]
pub struct Grid<T> {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<T>>,
}

impl<T: Copy> Grid<T> {
    /// A grid covering [x0, x1] x [y0, y1].
    pub fn new(x0: f64, y0: f64, x1: f64, y1: f64, cell: f64) -> Self {
        let nx = (((x1 - x0) / cell).ceil() as usize).max(1);
        let ny = (((y1 - y0) / cell).ceil() as usize).max(1);
        Grid { x0, y0, cell, nx, ny, cells: vec![Vec::new(); nx * ny] }
    }

    fn index(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let cx = ((x - self.x0) / self.cell).floor();
        let cy = ((y - self.y0) / self.cell).floor();
        if cx < 0.0 || cy < 0.0 || cx >= self.nx as f64 || cy >= self.ny as f64 {
            return None;
        }
        Some((cx as usize, cy as usize))
    }

    /// Insert `item` into every cell overlapping the box [x0, x1] x [y0, y1].
    pub fn insert_box(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, item: T) {
        let clampi = |v: f64, n: usize| (v.floor().max(0.0) as usize).min(n - 1);
        let ax = clampi((x0 - self.x0) / self.cell, self.nx);
        let bx = clampi((x1 - self.x0) / self.cell, self.nx);
        let ay = clampi((y0 - self.y0) / self.cell, self.ny);
        let by = clampi((y1 - self.y0) / self.cell, self.ny);
        for cy in ay..=by {
            for cx in ax..=bx {
                self.cells[cy * self.nx + cx].push(item);
            }
        }
    }

    /// Items of the cell holding (x, y); empty outside the grid.
    pub fn at(&self, x: f64, y: f64) -> &[T] {
        match self.index(x, y) {
            Some((cx, cy)) => &self.cells[cy * self.nx + cx],
            None => &[],
        }
    }

    /// Items of all cells overlapping the box, possibly with repeats.
    pub fn in_box(&self, x0: f64, y0: f64, x1: f64, y1: f64, out: &mut Vec<T>) {
        let clampi = |v: f64, n: usize| (v.floor().max(0.0) as usize).min(n - 1);
        if x1 < self.x0 || y1 < self.y0 {
            return;
        }
        let ax = clampi((x0 - self.x0) / self.cell, self.nx);
        let bx = clampi((x1 - self.x0) / self.cell, self.nx);
        let ay = clampi((y0 - self.y0) / self.cell, self.ny);
        let by = clampi((y1 - self.y0) / self.cell, self.ny);
        for cy in ay..=by {
            for cx in ax..=bx {
                out.extend_from_slice(&self.cells[cy * self.nx + cx]);
            }
        }
    }
}
