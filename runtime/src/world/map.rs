//! A town's ground as a top-down raster, and the ground pass of the
//! renderer that reads it through a camera's [`GroundTable`].
//!
//! Owns [`GroundMap`]: one [`Class`] per cell of a square grid over the
//! town (road, road line, sidewalk, ...), with its origin and cell size,
//! painted at start ([`GroundMap::fill_rect`]); and [`render_ground`],
//! which writes the class each pixel below the horizon sees for a car at a
//! pose: one rigid transform and one lookup per pixel, nothing allocated.
//! Outside the map the ground is [`Class::None`]; so is the sky (vertical
//! things are drawn by later passes). Never panics.

use crate::world::camera::{GroundTable, Pose};
use crate::world::classes::Class;

/// The ground classes of a town on a square grid.
#[derive(Debug, Clone)]
pub struct GroundMap {
    /// World `x`, `y` of the grid's corner (cell (0, 0)'s lower left), m.
    origin: [f64; 2],
    /// Cell side, m.
    cell: f64,
    cols: usize,
    rows: usize,
    cells: Vec<Class>,
}

impl GroundMap {
    /// A map of `cols × rows` cells of `cell` metres from `origin`, all
    /// `fill`; `None` for an empty grid or a cell size that is not a
    /// positive finite number.
    pub fn new(
        origin: [f64; 2],
        cell: f64,
        cols: usize,
        rows: usize,
        fill: Class,
    ) -> Option<GroundMap> {
        let n = cols.checked_mul(rows).filter(|&n| n > 0)?;
        if !(cell.is_finite() && cell > 0.0) {
            return None;
        }
        Some(GroundMap {
            origin,
            cell,
            cols,
            rows,
            cells: vec![fill; n],
        })
    }

    /// The class at world `(x, y)`; [`Class::None`] outside the map.
    pub fn at(&self, x: f64, y: f64) -> Class {
        let c = ((x - self.origin[0]) / self.cell).floor();
        let r = ((y - self.origin[1]) / self.cell).floor();
        if c < 0.0 || r < 0.0 || c >= self.cols as f64 || r >= self.rows as f64 {
            return Class::None;
        }
        self.cells[r as usize * self.cols + c as usize]
    }

    /// Paint the cells whose centres lie in the world rectangle
    /// `[x0, x1) × [y0, y1)` with `class`.
    pub fn fill_rect(&mut self, [x0, y0]: [f64; 2], [x1, y1]: [f64; 2], class: Class) {
        let col = |x: f64| ((x - self.origin[0]) / self.cell - 0.5).ceil().max(0.0);
        let row = |y: f64| ((y - self.origin[1]) / self.cell - 0.5).ceil().max(0.0);
        let (c0, c1) = (col(x0) as usize, (col(x1) as usize).min(self.cols));
        let (r0, r1) = (row(y0) as usize, (row(y1) as usize).min(self.rows));
        for r in r0..r1 {
            let line = &mut self.cells[r * self.cols..(r + 1) * self.cols];
            for cell in line.iter_mut().take(c1).skip(c0) {
                *cell = class;
            }
        }
    }
}

/// Write into `out` (row by row, `width × height` of the table's camera)
/// the ground class each pixel sees for a car at `pose`; pixels at or above
/// the horizon get [`Class::None`]. `out` shorter than the image is filled
/// as far as it goes.
pub fn render_ground(table: &GroundTable, map: &GroundMap, pose: &Pose, out: &mut [Class]) {
    let (w, _) = table.size();
    let (s, c) = pose.yaw.sin_cos();
    for (k, px) in out.iter_mut().enumerate() {
        let (i, j) = ((k % w as usize) as u32, (k / w as usize) as u32);
        *px = match table.car(i, j) {
            Some([x, y]) => {
                let (x, y) = (f64::from(x), f64::from(y));
                map.at(pose.x + c * x - s * y, pose.y + s * x + c * y)
            }
            None => Class::None,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::camera::Camera;

    /// A straight road along the world's x: 7 m of road (two 3.5 m lanes)
    /// with a 0.15 m centre line, 3 m sidewalks either side.
    fn straight_road() -> GroundMap {
        let mut m = GroundMap::new([-50.0, -30.0], 0.05, 4000, 1200, Class::None).unwrap();
        m.fill_rect([-50.0, -6.5], [150.0, 6.5], Class::Sidewalk);
        m.fill_rect([-50.0, -3.5], [150.0, 3.5], Class::Road);
        m.fill_rect([-50.0, -0.075], [150.0, 0.075], Class::RoadLine);
        m
    }

    #[test]
    fn the_map_reads_back_what_was_painted() {
        let m = straight_road();
        assert_eq!(m.at(10.0, 0.0), Class::RoadLine);
        assert_eq!(m.at(10.0, 2.0), Class::Road);
        assert_eq!(m.at(10.0, -5.0), Class::Sidewalk);
        assert_eq!(m.at(10.0, 9.0), Class::None);
        assert_eq!(m.at(500.0, 0.0), Class::None);
        assert!(GroundMap::new([0.0, 0.0], 0.0, 1, 1, Class::Road).is_none());
        assert!(GroundMap::new([0.0, 0.0], 1.0, 0, 1, Class::Road).is_none());
    }

    #[test]
    fn each_pixel_shows_the_class_painted_where_its_ray_meets_the_ground() {
        let cam = Camera::carla100_central();
        let table = GroundTable::new(&cam);
        let map = straight_road();
        // In the right lane (y = −1.75), heading along the road.
        let pose = Pose {
            x: 0.0,
            y: -1.75,
            yaw: 0.0,
        };
        let mut out = vec![Class::None; 800 * 600];
        render_ground(&table, &map, &pose, &mut out);
        // Pixel for pixel: the class at the pixel's ground point.
        for (k, &got) in out.iter().enumerate() {
            let (i, j) = ((k % 800) as u32, (k / 800) as u32);
            let want = match cam.ground(&pose, f64::from(i) + 0.5, f64::from(j) + 0.5) {
                Some(p) => map.at(p.x, p.y),
                None => Class::None,
            };
            // f32 car coordinates may move a point across a cell edge.
            if got != want {
                let p = cam
                    .ground(&pose, f64::from(i) + 0.5, f64::from(j) + 0.5)
                    .unwrap();
                let on_edge = |v: f64| ((v / 0.05) - (v / 0.05).round()).abs() < 1e-3;
                assert!(
                    on_edge(p.x + 50.0) || on_edge(p.y + 30.0),
                    "({i},{j}) {got:?} {want:?}"
                );
            }
        }
        // What a person would check: the bottom middle is our lane's road,
        // the centre line is left of it, the sky is None.
        assert_eq!(out[599 * 800 + 400], Class::Road);
        assert_eq!(out[100 * 800 + 400], Class::None);
        let row = &out[450 * 800..451 * 800];
        let line = row.iter().position(|&c| c == Class::RoadLine).unwrap();
        assert!(
            line < 400,
            "the centre line is left of the car: column {line}"
        );
        assert!(row.contains(&Class::Sidewalk));
    }
}
