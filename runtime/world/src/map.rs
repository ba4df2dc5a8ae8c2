//! A town's ground as a top-down raster, and the ground pass of the
//! renderer that reads it through a camera's [`GroundTable`].
//!
//! Owns [`Surface`] (what a patch of ground is made of: asphalt, a lane
//! line, a kerb, grass, ...; each has its segmentation [`Class`] and its
//! own colour), [`GroundMap`]: one [`Surface`] per cell of a square grid
//! over the town, with its origin and cell size, painted at start
//! ([`GroundMap::fill_rect`], [`GroundMap::paint`]); and [`render_ground`],
//! which writes the surface each pixel below the horizon sees for a car at
//! a pose: one rigid transform and one lookup per pixel, nothing allocated.
//! Outside the map the ground is [`Surface::Void`]; so is the sky (vertical
//! things are drawn by later passes). Never panics.

use crate::camera::{GroundTable, Pose};
use crate::classes::Class;

/// What a cell of ground is made of. Surfaces that look different but mean
/// the same to CARLA's segmentation share a [`Class`] (a kerb and the
/// pavement behind it are both `Sidewalk`; lane lines, stop lines and
/// crossings are all `RoadLine`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Surface {
    /// Nothing: outside the town (and the sky).
    Void = 0,
    /// Grass beside the roads (CARLA 0.8 has no terrain tag: `Vegetation`).
    Grass,
    /// The road.
    Asphalt,
    /// The dashed line between the two lanes.
    LaneLine,
    /// The line a car stops before at a junction.
    StopLine,
    /// A zebra crossing's stripes.
    Crossing,
    /// The kerb between road and pavement.
    Kerb,
    /// The sidewalk.
    Pavement,
    /// Under a building (never seen: the building stands on it).
    Footprint,
}

impl Surface {
    /// Its segmentation tag.
    pub const fn class(self) -> Class {
        match self {
            Surface::Void => Class::None,
            Surface::Grass => Class::Vegetation,
            Surface::Asphalt => Class::Road,
            Surface::LaneLine | Surface::StopLine | Surface::Crossing => Class::RoadLine,
            Surface::Kerb | Surface::Pavement => Class::Sidewalk,
            Surface::Footprint => Class::Building,
        }
    }
}

/// The ground surfaces of a town on a square grid.
#[derive(Debug, Clone)]
pub struct GroundMap {
    /// World `x`, `y` of the grid's corner (cell (0, 0)'s lower left), m.
    origin: [f64; 2],
    /// Cell side, m.
    cell: f64,
    cols: usize,
    rows: usize,
    /// Tiles across.
    tiles_x: usize,
    /// The cells in [`TILE`] × [`TILE`] tiles, tile by tile, each row by
    /// row ([`tiled`]): the cells a camera row samples lie near each other
    /// on the ground, so they share cache lines and pages.
    cells: Vec<Surface>,
}

/// The side of a tile of cells (a power of two).
pub const TILE: usize = 32;

/// Where cell `(c, r)` of a map `tiles_x` tiles across is stored.
#[inline]
pub fn tiled(tiles_x: usize, c: usize, r: usize) -> usize {
    (((r / TILE) * tiles_x + c / TILE) * TILE + r % TILE) * TILE + c % TILE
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
        fill: Surface,
    ) -> Option<GroundMap> {
        cols.checked_mul(rows).filter(|&n| n > 0)?;
        if !(cell.is_finite() && cell > 0.0) {
            return None;
        }
        let tiles_x = cols.div_ceil(TILE);
        let n = tiles_x
            .checked_mul(rows.div_ceil(TILE))?
            .checked_mul(TILE * TILE)?;
        Some(GroundMap {
            origin,
            cell,
            cols,
            rows,
            tiles_x,
            cells: vec![fill; n],
        })
    }

    /// The surface at world `(x, y)`; [`Surface::Void`] outside the map.
    pub fn at(&self, x: f64, y: f64) -> Surface {
        let c = ((x - self.origin[0]) / self.cell).floor();
        let r = ((y - self.origin[1]) / self.cell).floor();
        if c < 0.0 || r < 0.0 || c >= self.cols as f64 || r >= self.rows as f64 {
            return Surface::Void;
        }
        self.cells[tiled(self.tiles_x, c as usize, r as usize)]
    }

    /// The raw grid, for a renderer's inner loop: cell `(c, r)` is
    /// `cells[tiled(tiles_x, c, r)]` and covers `origin + cell · [c, c + 1)
    /// × [r, r + 1)`.
    pub fn grid(&self) -> Grid<'_> {
        Grid {
            origin: self.origin,
            cell: self.cell,
            cols: self.cols,
            rows: self.rows,
            tiles_x: self.tiles_x,
            cells: &self.cells,
        }
    }

    /// The world rectangle the map covers: its lower-left and upper-right
    /// corners.
    pub fn extent(&self) -> ([f64; 2], [f64; 2]) {
        let [x, y] = self.origin;
        (
            [x, y],
            [
                x + self.cols as f64 * self.cell,
                y + self.rows as f64 * self.cell,
            ],
        )
    }

    /// Cell side, m.
    pub fn cell(&self) -> f64 {
        self.cell
    }

    /// Paint the cells whose centres lie in the world rectangle
    /// `[x0, x1) × [y0, y1)` with `surface`.
    pub fn fill_rect(&mut self, lo: [f64; 2], hi: [f64; 2], surface: Surface) {
        self.paint(lo, hi, |_, _| Some(surface));
    }

    /// Visit the cells whose centres lie in the world rectangle `[x0, x1) ×
    /// [y0, y1)`, and give each the surface `f` returns for its centre
    /// (`None` leaves it as it is).
    pub fn paint(
        &mut self,
        [x0, y0]: [f64; 2],
        [x1, y1]: [f64; 2],
        mut f: impl FnMut(f64, f64) -> Option<Surface>,
    ) {
        let col = |x: f64| ((x - self.origin[0]) / self.cell - 0.5).ceil().max(0.0);
        let row = |y: f64| ((y - self.origin[1]) / self.cell - 0.5).ceil().max(0.0);
        let (c0, c1) = (col(x0) as usize, (col(x1) as usize).min(self.cols));
        let (r0, r1) = (row(y0) as usize, (row(y1) as usize).min(self.rows));
        for r in r0..r1 {
            let y = self.origin[1] + (r as f64 + 0.5) * self.cell;
            for c in c0..c1 {
                let x = self.origin[0] + (c as f64 + 0.5) * self.cell;
                if let Some(s) = f(x, y) {
                    self.cells[tiled(self.tiles_x, c, r)] = s;
                }
            }
        }
    }
}

/// A read-only view of a [`GroundMap`]'s cells.
#[derive(Debug, Clone, Copy)]
pub struct Grid<'a> {
    /// World `x`, `y` of cell (0, 0)'s lower-left corner, m.
    pub origin: [f64; 2],
    /// Cell side, m.
    pub cell: f64,
    /// Columns.
    pub cols: usize,
    /// Rows.
    pub rows: usize,
    /// Tiles across.
    pub tiles_x: usize,
    /// The cells, tiled ([`tiled`]).
    pub cells: &'a [Surface],
}

/// Write into `out` (row by row, `width × height` of the table's camera)
/// the ground surface each pixel sees for a car at `pose`; pixels at or
/// above the horizon get [`Surface::Void`]. `out` shorter than the image is
/// filled as far as it goes.
pub fn render_ground(table: &GroundTable, map: &GroundMap, pose: &Pose, out: &mut [Surface]) {
    let (w, _) = table.size();
    let (s, c) = pose.yaw.sin_cos();
    for (k, px) in out.iter_mut().enumerate() {
        let (i, j) = ((k % w as usize) as u32, (k / w as usize) as u32);
        *px = match table.car(i, j) {
            Some([x, y]) => {
                let (x, y) = (f64::from(x), f64::from(y));
                map.at(pose.x + c * x - s * y, pose.y + s * x + c * y)
            }
            None => Surface::Void,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;

    /// A straight road along the world's x: 7 m of road (two 3.5 m lanes)
    /// with a 0.15 m centre line, 3 m sidewalks either side.
    fn straight_road() -> GroundMap {
        let mut m = GroundMap::new([-50.0, -30.0], 0.05, 4000, 1200, Surface::Void).unwrap();
        m.fill_rect([-50.0, -6.5], [150.0, 6.5], Surface::Pavement);
        m.fill_rect([-50.0, -3.5], [150.0, 3.5], Surface::Asphalt);
        m.fill_rect([-50.0, -0.075], [150.0, 0.075], Surface::LaneLine);
        m
    }

    #[test]
    fn the_map_reads_back_what_was_painted() {
        let m = straight_road();
        assert_eq!(m.at(10.0, 0.0), Surface::LaneLine);
        assert_eq!(m.at(10.0, 2.0), Surface::Asphalt);
        assert_eq!(m.at(10.0, -5.0), Surface::Pavement);
        assert_eq!(m.at(10.0, 9.0), Surface::Void);
        assert_eq!(m.at(500.0, 0.0), Surface::Void);
        assert!(GroundMap::new([0.0, 0.0], 0.0, 1, 1, Surface::Asphalt).is_none());
        assert!(GroundMap::new([0.0, 0.0], 1.0, 0, 1, Surface::Asphalt).is_none());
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
        let mut out = vec![Surface::Void; 800 * 600];
        render_ground(&table, &map, &pose, &mut out);
        // Pixel for pixel: the class at the pixel's ground point.
        for (k, &got) in out.iter().enumerate() {
            let (i, j) = ((k % 800) as u32, (k / 800) as u32);
            let want = match cam.ground(&pose, f64::from(i) + 0.5, f64::from(j) + 0.5) {
                Some(p) => map.at(p.x, p.y),
                None => Surface::Void,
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
        assert_eq!(out[599 * 800 + 400], Surface::Asphalt);
        assert_eq!(out[100 * 800 + 400], Surface::Void);
        let row = &out[450 * 800..451 * 800];
        let line = row.iter().position(|&c| c == Surface::LaneLine).unwrap();
        assert!(
            line < 400,
            "the centre line is left of the car: column {line}"
        );
        assert!(row.contains(&Surface::Pavement));
    }
}
