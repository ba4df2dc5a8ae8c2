//! The renderer: what a camera on the car sees, in colour and in CARLA 0.8's
//! segmentation, with the light state of traffic-light pixels.
//!
//! Owns [`Renderer`] (one per camera: its [`GroundTable`], each ground
//! pixel's depth, and the per-weather tables), [`Frame`] (the three images
//! of one camera: RGB, the class id of every pixel, and its
//! [`LightState`]), [`Solid`] (an upright box: a building, a car's body, a
//! pedestrian, a pole, a light's head or lamp) and [`Palette`] (each town's
//! colours). A frame is drawn in three passes:
//!
//! 1. **solids**, nearest first, on an empty depth buffer: each box near
//!    enough and in view has its faces toward the camera clipped to the
//!    near plane, projected, and filled span by span with a depth test (the
//!    depth of a planar face is exact at every pixel centre: `1 / z` is
//!    affine in the image); faces are lit by the sun by their normal, lamps
//!    glow;
//! 2. **sky and ground**, where no solid was drawn (every solid stands on
//!    the ground, so a solid on a ray is always nearer than the ground the
//!    ray meets): every pixel below the horizon looks up the surface its
//!    ground point lies on (one transform, one lookup), lit by the
//!    weather's sun and sky, textured by a hash of its map cell, hazed by
//!    distance, and on wet roads mixed with the mirrored sky; pixels above
//!    it get the sky's gradient and clouds;
//! 3. **rain**: streaks drawn on the colour image only, as CARLA's
//!    segmentation has no rain.
//!
//! What this renderer is not: there are no shadows, reflections of solids,
//! textures on solids, or anti-aliasing; solids are boxes; the ground is
//! flat. Classes are exact at pixel centres. [`Renderer::new`] and
//! [`Frame::new`] allocate (at start); [`Renderer::render`] allocates
//! nothing, reads no clock, does no I/O and never panics.

use crate::camera::{Camera, Pose};
use crate::classes::{Class, LightState};
use crate::draw::Draw;
use crate::map::{Surface, tiled};
use crate::town::{Town, TownId};
use crate::weather::Weather;

/// Solids farther than this are not drawn, m.
pub const FAR: f64 = 250.0;
/// The near plane, m.
const NEAR: f64 = 0.05;
/// Fog table: one entry per `1 / FOG_STEP` metres of depth.
const FOG_STEP: f64 = 2.0;
const FOG_ENTRIES: usize = 1024;

/// An upright box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solid {
    /// The centre of its footprint, world m.
    pub centre: [f64; 2],
    /// Its heading, rad (its first half-extent is along it).
    pub yaw: f64,
    /// Half its length and half its width, m.
    pub half: [f64; 2],
    /// Its bottom and top heights, m.
    pub z: [f64; 2],
    /// Its segmentation tag.
    pub class: Class,
    /// Its colour (lit by the weather unless it glows).
    pub colour: [u8; 3],
    /// The light state its pixels carry ([`LightState::NotALight`] for all
    /// but traffic-light heads and lamps).
    pub light: LightState,
    /// Whether it glows (a lit lamp): not shaded, not hazed as much.
    pub glow: bool,
}

/// A town's colours, linear RGB 0–255.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Palette {
    surfaces: [[f32; 3]; 9],
    buildings: [[f32; 3]; 4],
}

impl Palette {
    /// The palette of a town.
    pub fn of(town: TownId) -> Palette {
        match town {
            TownId::Town01 => Palette {
                surfaces: [
                    [0.0, 0.0, 0.0],       // Void
                    [92.0, 128.0, 60.0],   // Grass
                    [88.0, 88.0, 92.0],    // Asphalt
                    [232.0, 232.0, 228.0], // LaneLine
                    [240.0, 240.0, 240.0], // StopLine
                    [236.0, 236.0, 236.0], // Crossing
                    [168.0, 166.0, 160.0], // Kerb
                    [182.0, 172.0, 158.0], // Pavement
                    [70.0, 70.0, 70.0],    // Footprint
                ],
                buildings: [
                    [186.0, 154.0, 122.0],
                    [150.0, 118.0, 98.0],
                    [204.0, 194.0, 172.0],
                    [128.0, 114.0, 104.0],
                ],
            },
            TownId::Town02 => Palette {
                surfaces: [
                    [0.0, 0.0, 0.0],
                    [118.0, 124.0, 72.0],
                    [70.0, 72.0, 80.0],
                    [236.0, 206.0, 80.0],
                    [238.0, 238.0, 238.0],
                    [230.0, 230.0, 230.0],
                    [142.0, 142.0, 146.0],
                    [150.0, 152.0, 158.0],
                    [70.0, 70.0, 70.0],
                ],
                buildings: [
                    [112.0, 122.0, 142.0],
                    [164.0, 92.0, 80.0],
                    [192.0, 192.0, 204.0],
                    [92.0, 92.0, 98.0],
                ],
            },
        }
    }

    /// The colour of a building of tint `tint` (a draw in `[0, 1)`).
    pub fn building(&self, tint: f64) -> [u8; 3] {
        let k = ((tint * 4.0) as usize).min(3);
        self.buildings[k].map(|v| v as u8)
    }
}

/// The town's buildings as solids, in its palette.
pub fn buildings(town: &Town) -> Vec<Solid> {
    let palette = Palette::of(town.id);
    town.buildings
        .iter()
        .map(|b| Solid {
            centre: [(b.lo[0] + b.hi[0]) / 2.0, (b.lo[1] + b.hi[1]) / 2.0],
            yaw: 0.0,
            half: [(b.hi[0] - b.lo[0]) / 2.0, (b.hi[1] - b.lo[1]) / 2.0],
            z: [0.0, b.height],
            class: Class::Building,
            colour: palette.building(b.tint),
            light: LightState::NotALight,
            glow: false,
        })
        .collect()
}

/// How many solids one frame draws at most (those past it, in the order
/// the lists give them, are left out rather than allocate on the tick).
pub const SOLIDS_PER_FRAME: usize = 8192;
/// The sky panorama's columns over a full turn (a power of two).
const AZ_BINS: usize = 4096;
/// The ground's grain: levels of brightness a cell's hash picks from.
const GRAIN_LEVELS: usize = 16;
/// Levels of haze a solid's face is shaded at.
const HAZE_LEVELS: usize = 32;
/// Colours per ground row: every surface at every grain level.
const ROW_TABLE: usize = SURFACES.len() * GRAIN_LEVELS;
/// Every surface, in id order.
const SURFACES: [Surface; 9] = [
    Surface::Void,
    Surface::Grass,
    Surface::Asphalt,
    Surface::LaneLine,
    Surface::StopLine,
    Surface::Crossing,
    Surface::Kerb,
    Surface::Pavement,
    Surface::Footprint,
];

/// One camera's images.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Colour, RGB, row by row.
    pub rgb: Vec<u8>,
    /// CARLA 0.8's class id of every pixel.
    pub class: Vec<u8>,
    /// The [`LightState`] of every pixel.
    pub light: Vec<u8>,
    /// One over the depth along the view (0 for the sky): the depth buffer.
    inv_depth: Vec<f32>,
    /// Scratch: the solids in view, nearest first.
    order: Vec<(f32, u32, u32)>,
    /// Per row, the columns `[first, last]` solids were drawn in
    /// (`first > last`: none); outside them sky and ground skip the test.
    covered: Vec<(u32, u32)>,
}

impl PartialEq for Frame {
    /// Frames are equal when their images are (the depth buffer and the
    /// scratch are the renderer's).
    fn eq(&self, other: &Frame) -> bool {
        (self.width, self.height) == (other.width, other.height)
            && self.rgb == other.rgb
            && self.class == other.class
            && self.light == other.light
    }
}

impl Frame {
    /// A frame for a camera's image size.
    pub fn new(camera: &Camera) -> Frame {
        let n = camera.width as usize * camera.height as usize;
        Frame {
            width: camera.width,
            height: camera.height,
            rgb: vec![0; 3 * n],
            class: vec![0; n],
            light: vec![0; n],
            inv_depth: vec![0.0; n],
            order: Vec::with_capacity(SOLIDS_PER_FRAME),
            covered: vec![(u32::MAX, 0); camera.height as usize],
        }
    }

    /// The class of pixel `(i, j)`.
    pub fn class_at(&self, i: u32, j: u32) -> Option<Class> {
        let k = j as usize * self.width as usize + i as usize;
        (i < self.width)
            .then(|| self.class.get(k).copied().and_then(Class::from_id))
            .flatten()
    }
}

/// A row of the image below the horizon: the ground point its first
/// pixel sees (car frame), the step to the next pixel's (a camera without
/// roll sees a row's ground points on a line, evenly spaced), and one over
/// its depth along the view (the same for the whole row).
#[derive(Debug, Clone, Copy)]
struct Row {
    car0: [f64; 2],
    step: [f64; 2],
    inv_z: f32,
}

/// The per-weather tables.
#[derive(Debug, Clone)]
struct Lighting {
    /// Per ground row, [`ROW_TABLE`] colours: each surface at each grain
    /// level, lit, hazed by the row's depth, and on wet road mixed with the
    /// sky it mirrors.
    rows: Vec<[u8; 3]>,
    /// The sky above the horizon: rows × [`AZ_BINS`] azimuths.
    sky: Vec<[u8; 3]>,
    /// The colour haze tends to, and its share by depth.
    haze: [f32; 3],
    fog: Vec<f32>,
    sun: [f64; 3],
    ambient: f32,
    direct: f32,
    sun_colour: [f32; 3],
    rain: f64,
}

/// What one camera needs to draw frames.
#[derive(Debug, Clone)]
pub struct Renderer {
    camera: Camera,
    /// The first row below the horizon, and every row from it down.
    first_ground_row: usize,
    rows: Vec<Row>,
    /// Each column's azimuth to the left of the view, in sky bins, and
    /// each row's elevation, rad.
    col_bins: Vec<i32>,
    row_el: Vec<f32>,
    palette: Palette,
    lighting: Lighting,
}

impl Renderer {
    /// A renderer for `camera` in `town`'s palette and `weather`.
    pub fn new(camera: Camera, town: TownId, weather: &Weather) -> Renderer {
        let origin = Pose {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
        };
        let to_cam = camera.to_world(&origin).inverse();
        let (w, h) = (camera.width, camera.height);
        let mut rows = Vec::new();
        let mut first_ground_row = h as usize;
        for j in 0..h {
            let v = f64::from(j) + 0.5;
            let (Some(p0), Some(p1)) = (
                camera.ground(&origin, 0.5, v),
                camera.ground(&origin, f64::from(w) - 0.5, v),
            ) else {
                continue;
            };
            first_ground_row = first_ground_row.min(j as usize);
            let z = to_cam.transform_point(&p0).z;
            let n = f64::from(w.max(2) - 1);
            rows.push(Row {
                car0: [p0.x, p0.y],
                step: [(p1.x - p0.x) / n, (p1.y - p0.y) / n],
                inv_z: (1.0 / z) as f32,
            });
        }
        let (f, (cx, cy)) = (camera.focal(), camera.centre());
        let col_bins = (0..w)
            .map(|i| {
                let az = (-(f64::from(i) + 0.5 - cx) / f).atan();
                (az / std::f64::consts::TAU * AZ_BINS as f64).round() as i32
            })
            .collect();
        let row_el = (0..h)
            .map(|j| (camera.mount.pitch - ((f64::from(j) + 0.5 - cy) / f).atan()) as f32)
            .collect();
        let mut r = Renderer {
            camera,
            first_ground_row,
            rows,
            col_bins,
            row_el,
            palette: Palette::of(town),
            lighting: Lighting {
                rows: Vec::new(),
                sky: Vec::new(),
                haze: [0.0; 3],
                fog: Vec::new(),
                sun: [0.0, 0.0, 1.0],
                ambient: 0.0,
                direct: 0.0,
                sun_colour: [1.0; 3],
                rain: 0.0,
            },
        };
        r.set_weather(weather);
        r
    }

    /// Its camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Switch to another weather (rebuilds the per-weather tables:
    /// allocates; between episodes, not on the tick).
    pub fn set_weather(&mut self, w: &Weather) {
        let sunset = ((45.0 - w.sun_altitude) / 30.0).clamp(0.0, 1.0) as f32;
        let cloud = w.cloudiness as f32;
        let mix = |a: [f32; 3], b: [f32; 3], t: f32| [0, 1, 2].map(|i| a[i] * (1.0 - t) + b[i] * t);
        // Sun and sky: warmer and lower at sunset, grey under cloud.
        let sun_colour = mix([1.0, 0.97, 0.9], [1.0, 0.7, 0.45], sunset);
        let zenith = mix(
            mix([62.0, 118.0, 204.0], [58.0, 76.0, 134.0], sunset),
            [118.0, 122.0, 130.0],
            cloud,
        );
        let horizon = mix(
            mix([176.0, 204.0, 236.0], [246.0, 168.0, 104.0], sunset),
            [166.0, 168.0, 172.0],
            cloud,
        );
        let dim = 1.0 - 0.35 * w.rain as f32 - 0.15 * cloud;
        let direct = (0.75 * (1.0 - 0.85 * cloud)) * dim;
        let ambient = (0.45 + 0.2 * cloud) * dim;
        let sun = w.sun();
        let ground_light = ambient + direct * sun[2] as f32;
        let mut surfaces = self.palette.surfaces;
        for (k, s) in surfaces.iter_mut().enumerate() {
            let wet = if k == Surface::Asphalt as usize {
                1.0 - 0.35 * w.wetness as f32
            } else {
                1.0 - 0.15 * w.wetness as f32
            };
            for (i, v) in s.iter_mut().enumerate() {
                *v *= ground_light * wet * (0.7 + 0.3 * sun_colour[i]);
            }
        }
        let haze = mix(horizon, [150.0, 152.0, 156.0], (w.rain as f32).min(1.0));
        // Visibility: the depth at which haze covers 63 %.
        let visibility = 900.0 / (1.0 + 25.0 * w.fog + 2.0 * w.rain);
        let fog: Vec<f32> = (0..FOG_ENTRIES)
            .map(|k| (1.0 - (-(k as f64 / FOG_STEP) / visibility).exp()) as f32)
            .collect();
        let sky_at = |el: f32| mix(horizon, zenith, (el / 1.2).clamp(0.0, 1.0).sqrt());
        let horizon_row = self.camera.horizon_row();
        let h = f64::from(self.camera.height);
        let mut grain = [0.0; GRAIN_LEVELS];
        for (k, g) in grain.iter_mut().enumerate() {
            *g = 0.97 + 0.06 * (k as f32 / (GRAIN_LEVELS - 1) as f32);
        }
        let mut row_tables = Vec::with_capacity(self.rows.len() * ROW_TABLE);
        for (r, row) in self.rows.iter().enumerate() {
            let j = self.first_ground_row + r;
            let haze_share = fog_of(&fog, 1.0 / row.inv_z);
            // Grazing views mirror more (a Fresnel-like falloff), and a
            // ground pixel looking down by an angle mirrors the sky up by it.
            let t = ((j as f64 + 0.5 - horizon_row) / (h - horizon_row)).clamp(0.0, 1.0);
            let wet = (w.wetness * 0.65 * (1.0 - t).powi(3)) as f32;
            let mirror = sky_at(-self.row_el[j]);
            let dry = (1.0 - haze_share, haze.map(|v| v * haze_share));
            let wet = (
                (1.0 - haze_share) * (1.0 - wet),
                [0, 1, 2].map(|i| haze[i] * haze_share + mirror[i] * wet * (1.0 - haze_share)),
            );
            for (k, surface) in SURFACES.iter().enumerate() {
                let (kp, ad) = if matches!(surface, Surface::Asphalt | Surface::LaneLine) {
                    wet
                } else {
                    dry
                };
                for g in grain {
                    row_tables.push(
                        [0, 1, 2]
                            .map(|ch| (surfaces[k][ch] * g * kp + ad[ch]).clamp(0.0, 255.0) as u8),
                    );
                }
            }
        }
        // The sky: gradient by elevation, clouds as value noise over
        // azimuth and elevation, so they turn with the car.
        let cloud_colour = mix(
            [236.0, 236.0, 240.0],
            [140.0, 142.0, 148.0],
            (cloud - 0.3).max(0.0),
        );
        let mut sky = Vec::with_capacity(self.first_ground_row * AZ_BINS);
        for j in 0..self.first_ground_row {
            let el = self.row_el[j].max(0.0);
            let base = sky_at(el);
            for b in 0..AZ_BINS {
                let az = (b as f64 / AZ_BINS as f64 * std::f64::consts::TAU) as f32;
                let c = if cloud > 0.0 {
                    let n = value_noise(az * 6.0 / (el + 0.35), el * 10.0);
                    let cover = ((n - (1.0 - cloud)) * 3.0).clamp(0.0, 1.0) * cloud.sqrt();
                    mix(base, cloud_colour, cover)
                } else {
                    base
                };
                sky.push(c.map(|v| v.clamp(0.0, 255.0) as u8));
            }
        }
        self.lighting = Lighting {
            rows: row_tables,
            sky,
            haze,
            fog,
            sun,
            ambient,
            direct,
            sun_colour,
            rain: w.rain,
        };
    }

    /// Draw what the camera sees from a car at `pose` in `town`, with the
    /// solids of each list in `solids` (the town's buildings, the agents,
    /// the lights), into `frame`; `tick` seeds the rain.
    pub fn render(
        &self,
        town: &Town,
        pose: &Pose,
        solids: &[&[Solid]],
        tick: u64,
        frame: &mut Frame,
    ) {
        if frame.width != self.camera.width || frame.height != self.camera.height {
            return;
        }
        // Solids first, on an empty depth buffer: every solid stands on
        // the ground (its boxes start at z >= 0), so along a ray that
        // meets the ground any solid it meets is nearer. Sky and ground
        // then fill only the pixels no solid covered, and pay no map
        // lookup under a building.
        frame.inv_depth.fill(0.0);
        frame.covered.fill((u32::MAX, 0));
        let to_world = self.camera.to_world(pose);
        let to_cam = to_world.inverse();
        let eye = to_world * nalgebra::Point3::origin();
        // Nearest first, so that the depth test turns most hidden pixels
        // away before shading them.
        let mut order = std::mem::take(&mut frame.order);
        order.clear();
        for (l, list) in solids.iter().enumerate() {
            for (k, s) in list.iter().enumerate() {
                if let Some(d) = self.in_view(s, &to_cam)
                    && order.len() < order.capacity()
                {
                    order.push((d, l as u32, k as u32));
                }
            }
        }
        order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        for &(_, l, k) in &order {
            if let Some(s) = solids.get(l as usize).and_then(|list| list.get(k as usize)) {
                self.solid(s, &to_cam, &eye, frame);
            }
        }
        frame.order = order;
        self.sky(pose, frame);
        self.ground(town, pose, frame);
        self.rain(tick, frame);
    }

    fn sky(&self, pose: &Pose, frame: &mut Frame) {
        let l = &self.lighting;
        let w = self.camera.width as usize;
        // AZ_BINS is a power of two: wrapping u32 arithmetic and a mask
        // take the azimuth round the turn, negative offsets included.
        let yaw_bin = (pose.yaw / std::f64::consts::TAU * AZ_BINS as f64).round() as i64 as u32;
        let mask = AZ_BINS as u32 - 1;
        for j in 0..self.first_ground_row {
            let pano = &l.sky[j * AZ_BINS..(j + 1) * AZ_BINS];
            let line = j * w..(j + 1) * w;
            let rgb = &mut frame.rgb[3 * line.start..3 * line.end];
            let (first, last) = frame.covered[j];
            let (a, b) = if first <= last {
                (first as usize, last as usize + 1)
            } else {
                (w, w)
            };
            // Outside the covered columns no test; inside, only where no
            // solid was drawn.
            for i in (0..a).chain(b..w) {
                let cb = self.col_bins[i];
                rgb[3 * i..3 * i + 3]
                    .copy_from_slice(&pano[(yaw_bin.wrapping_add(cb as u32) & mask) as usize]);
            }
            for i in a..b {
                if frame.inv_depth[line.start + i] == 0.0 {
                    let cb = self.col_bins[i];
                    rgb[3 * i..3 * i + 3]
                        .copy_from_slice(&pano[(yaw_bin.wrapping_add(cb as u32) & mask) as usize]);
                    frame.class[line.start + i] = Class::None.id();
                    frame.light[line.start + i] = LightState::NotALight as u8;
                }
            }
            frame.class[line.start..line.start + a].fill(Class::None.id());
            frame.class[line.start + b..line.end].fill(Class::None.id());
            frame.light[line.start..line.start + a].fill(LightState::NotALight as u8);
            frame.light[line.start + b..line.end].fill(LightState::NotALight as u8);
        }
    }

    fn ground(&self, town: &Town, pose: &Pose, frame: &mut Frame) {
        let l = &self.lighting;
        let w = self.camera.width as usize;
        let grid = town.map.grid();
        let (s, c) = pose.yaw.sin_cos();
        let inv = 1.0 / grid.cell;
        let classes = SURFACES.map(|s| s.class().id());
        let (cols, rows) = (grid.cols as f64, grid.rows as f64);
        for (r, row) in self.rows.iter().enumerate() {
            let j = self.first_ground_row + r;
            let table = &l.rows[r * ROW_TABLE..(r + 1) * ROW_TABLE];
            // The row's first ground point and step, in map cells.
            let x0 = (pose.x + c * row.car0[0] - s * row.car0[1] - grid.origin[0]) * inv;
            let y0 = (pose.y + s * row.car0[0] + c * row.car0[1] - grid.origin[1]) * inv;
            let dx = (c * row.step[0] - s * row.step[1]) * inv;
            let dy = (s * row.step[0] + c * row.step[1]) * inv;
            let line = j * w..(j + 1) * w;
            // The surface's colour and class at pixel i of the row.
            let look = |i: usize| -> (&[u8; 3], u8) {
                let (fx, fy) = (x0 + dx * i as f64, y0 + dy * i as f64);
                let (surface, hash) = if fx >= 0.0 && fy >= 0.0 && fx < cols && fy < rows {
                    let (ci, ri) = (fx as usize, fy as usize);
                    let cell = grid
                        .cells
                        .get(tiled(grid.tiles_x, ci, ri))
                        .copied()
                        .unwrap_or(Surface::Void);
                    (cell, cell_hash(ci, ri))
                } else {
                    (Surface::Void, 0)
                };
                let k = surface as usize;
                (&table[k * GRAIN_LEVELS + (hash as usize >> 4)], classes[k])
            };
            let (first, last) = frame.covered[j];
            let (a, b) = if first <= last {
                (first as usize, (last as usize + 1).min(w))
            } else {
                (w, w)
            };
            let rgb = &mut frame.rgb[3 * line.start..3 * line.end];
            let class = &mut frame.class[line.clone()];
            // Outside the columns solids were drawn in: no test.
            for i in (0..a).chain(b..w) {
                let (px, c) = look(i);
                rgb[3 * i..3 * i + 3].copy_from_slice(px);
                class[i] = c;
            }
            let (light, depth) = (&mut frame.light[line.clone()], &mut frame.inv_depth[line]);
            for i in a..b {
                if depth[i] == 0.0 {
                    let (px, c) = look(i);
                    rgb[3 * i..3 * i + 3].copy_from_slice(px);
                    class[i] = c;
                    light[i] = LightState::NotALight as u8;
                    depth[i] = row.inv_z;
                }
            }
            for range in [0..a, b..w] {
                light[range.clone()].fill(LightState::NotALight as u8);
                depth[range].fill(row.inv_z);
            }
        }
    }

    /// The squared distance of a solid from the camera when some of it may
    /// be in view and near enough; `None` when it cannot be seen.
    fn in_view(&self, s: &Solid, to_cam: &nalgebra::Isometry3<f64>) -> Option<f32> {
        let radius = s.half[0].hypot(s.half[1]);
        let mid = to_cam.transform_point(&nalgebra::Point3::new(
            s.centre[0],
            s.centre[1],
            (s.z[0] + s.z[1]) / 2.0,
        ));
        let reach = radius + (s.z[1] - s.z[0]) / 2.0;
        if mid.z < -reach || mid.z > FAR + reach {
            return None;
        }
        let tan_half = (self.camera.fov / 2.0).tan();
        if mid.x.abs() > mid.z.max(0.0) * tan_half + reach * 1.5 {
            return None;
        }
        Some(mid.coords.norm_squared() as f32)
    }

    fn solid(
        &self,
        s: &Solid,
        to_cam: &nalgebra::Isometry3<f64>,
        eye: &nalgebra::Point3<f64>,
        frame: &mut Frame,
    ) {
        use nalgebra::{Point3, Vector3};
        let (sn, cs) = s.yaw.sin_cos();
        let ax = [cs, sn];
        let ay = [-sn, cs];
        let corner = |u: f64, v: f64, z: f64| {
            Point3::new(
                s.centre[0] + ax[0] * u * s.half[0] + ay[0] * v * s.half[1],
                s.centre[1] + ax[1] * u * s.half[0] + ay[1] * v * s.half[1],
                z,
            )
        };
        let (z0, z1) = (s.z[0], s.z[1]);
        // Faces: four sides (outward normals along ±ax, ±ay), top, bottom.
        let sides: [Side; 4] = [
            ([1.0, 0.0], [(1.0, -1.0), (1.0, 1.0)]),
            ([0.0, 1.0], [(1.0, 1.0), (-1.0, 1.0)]),
            ([-1.0, 0.0], [(-1.0, 1.0), (-1.0, -1.0)]),
            ([0.0, -1.0], [(-1.0, -1.0), (1.0, -1.0)]),
        ];
        let l = &self.lighting;
        let shade = |n: Vector3<f64>| -> [f32; 3] {
            let base = s.colour.map(f32::from);
            if s.glow {
                return base;
            }
            let d = (n.x * l.sun[0] + n.y * l.sun[1] + n.z * l.sun[2]).max(0.0) as f32;
            [0, 1, 2].map(|i| base[i] * (l.ambient + l.direct * d * l.sun_colour[i]))
        };
        for (local_n, [(u0, v0), (u1, v1)]) in sides {
            let n = Vector3::new(
                ax[0] * local_n[0] + ay[0] * local_n[1],
                ax[1] * local_n[0] + ay[1] * local_n[1],
                0.0,
            );
            let p = corner(u0, v0, z0);
            if (eye - p).dot(&n) <= 0.0 {
                continue;
            }
            let quad = [
                corner(u0, v0, z0),
                corner(u1, v1, z0),
                corner(u1, v1, z1),
                corner(u0, v0, z1),
            ];
            self.face(&quad, &n, shade(n), s, to_cam, frame);
        }
        for (z, nz) in [(z1, 1.0), (z0, -1.0)] {
            if (eye.z - z) * nz <= 0.0 {
                continue;
            }
            let n = Vector3::new(0.0, 0.0, nz);
            let quad = [
                corner(-1.0, -1.0, z),
                corner(1.0, -1.0, z),
                corner(1.0, 1.0, z),
                corner(-1.0, 1.0, z),
            ];
            self.face(&quad, &n, shade(n), s, to_cam, frame);
        }
    }

    /// Fill one planar convex face, depth-tested.
    fn face(
        &self,
        quad: &[nalgebra::Point3<f64>; 4],
        normal: &nalgebra::Vector3<f64>,
        colour: [f32; 3],
        s: &Solid,
        to_cam: &nalgebra::Isometry3<f64>,
        frame: &mut Frame,
    ) {
        let cam: [nalgebra::Point3<f64>; 4] = quad.map(|p| to_cam.transform_point(&p));
        // Clip against the near plane (Sutherland–Hodgman, one plane).
        let mut poly = [[0.0f64; 3]; 8];
        let mut n = 0;
        for k in 0..4 {
            let (a, b) = (cam[k], cam[(k + 1) % 4]);
            let (ina, inb) = (a.z >= NEAR, b.z >= NEAR);
            if ina {
                poly[n] = [a.x, a.y, a.z];
                n += 1;
            }
            if ina != inb {
                let t = (NEAR - a.z) / (b.z - a.z);
                poly[n] = [a.x + t * (b.x - a.x), a.y + t * (b.y - a.y), NEAR];
                n += 1;
            }
        }
        if n < 3 {
            return;
        }
        let (f, (cx, cy)) = (self.camera.focal(), self.camera.centre());
        let mut uv = [[0.0f64; 2]; 8];
        let (mut vmin, mut vmax) = (f64::MAX, f64::MIN);
        for k in 0..n {
            let p = poly[k];
            uv[k] = [cx + f * p[0] / p[2], cy + f * p[1] / p[2]];
            vmin = vmin.min(uv[k][1]);
            vmax = vmax.max(uv[k][1]);
        }
        // The face's plane in camera coordinates: n · X = d; one over the
        // depth at pixel (u, v) is n · ((u − cx) / f, (v − cy) / f, 1) / d,
        // affine in u and v.
        let nc = to_cam.rotation * normal;
        let d = nc.x * cam[0].x + nc.y * cam[0].y + nc.z * cam[0].z;
        if d.abs() < 1e-12 {
            return;
        }
        let (a, b, c) = (
            nc.x / f / d,
            nc.y / f / d,
            (nc.z - nc.x * cx / f - nc.y * cy / f) / d,
        );
        let (w, h) = (self.camera.width as i64, self.camera.height as i64);
        let j0 = ((vmin - 0.5).ceil() as i64).max(0);
        let j1 = ((vmax - 0.5).floor() as i64).min(h - 1);
        let l = &self.lighting;
        let (class, light) = (s.class.id(), s.light as u8);
        let glow = if s.glow { 0.5 } else { 1.0 };
        // The face's colour at each level of haze: per pixel, a lookup.
        let mut hazed = [[0u8; 3]; HAZE_LEVELS];
        for (k, px) in hazed.iter_mut().enumerate() {
            let h = k as f32 / (HAZE_LEVELS - 1) as f32;
            *px = [0, 1, 2]
                .map(|ch| (colour[ch] * (1.0 - h) + l.haze[ch] * h).clamp(0.0, 255.0) as u8);
        }
        let level = |inv: f64| -> f32 {
            let z = if inv > 0.0 {
                (1.0 / inv) as f32
            } else {
                f32::INFINITY
            };
            fog_of(&l.fog, z) * glow * (HAZE_LEVELS - 1) as f32
        };
        for j in j0..=j1 {
            let v = j as f64 + 0.5;
            let (mut umin, mut umax) = (f64::MAX, f64::MIN);
            for k in 0..n {
                let (p, q) = (uv[k], uv[(k + 1) % n]);
                if (p[1] <= v && v < q[1]) || (q[1] <= v && v < p[1]) {
                    let u = p[0] + (v - p[1]) * (q[0] - p[0]) / (q[1] - p[1]);
                    umin = umin.min(u);
                    umax = umax.max(u);
                }
            }
            if umin > umax {
                continue;
            }
            let i0 = ((umin - 0.5).ceil() as i64).max(0);
            let i1 = ((umax - 0.5).floor() as i64).min(w - 1);
            if i0 > i1 {
                continue;
            }
            let inv0 = a * (i0 as f64 + 0.5) + b * v + c;
            let inv1 = inv0 + a * (i1 - i0) as f64;
            // Haze changes slowly along a span: linear between its ends.
            let (h0, h1) = (level(inv0), level(inv1));
            let dh = if i1 > i0 {
                (h1 - h0) / (i1 - i0) as f32
            } else {
                0.0
            };
            let row = (j * w) as usize;
            if let Some(c) = frame.covered.get_mut(j as usize) {
                *c = (c.0.min(i0 as u32), c.1.max(i1 as u32));
            }
            for i in i0..=i1 {
                let inv = (inv0 + a * (i - i0) as f64) as f32;
                let k = row + i as usize;
                if inv.is_nan() || inv <= frame.inv_depth[k] {
                    continue;
                }
                frame.inv_depth[k] = inv;
                frame.class[k] = class;
                frame.light[k] = light;
                let h = (h0 + dh * (i - i0) as f32 + 0.5) as usize;
                frame.rgb[3 * k..3 * k + 3].copy_from_slice(&hazed[h.min(HAZE_LEVELS - 1)]);
            }
        }
    }

    /// Rain streaks on the colour image, drawn from `tick`.
    fn rain(&self, tick: u64, frame: &mut Frame) {
        let rain = self.lighting.rain;
        if rain <= 0.0 {
            return;
        }
        let mut draw = Draw::new(tick, 0x5241_494E);
        let (w, h) = (f64::from(frame.width), f64::from(frame.height));
        let streaks = (rain * 900.0) as usize;
        for _ in 0..streaks {
            let (x, y) = (draw.uniform(0.0, w), draw.uniform(0.0, h));
            let len = draw.uniform(8.0, 28.0);
            let slant = draw.uniform(0.05, 0.2);
            for t in 0..len as usize {
                let (px, py) = (x + slant * t as f64, y + t as f64);
                if px >= w || py >= h {
                    break;
                }
                let k = py as usize * frame.width as usize + px as usize;
                for ch in frame.rgb[3 * k..3 * k + 3].iter_mut() {
                    *ch = (f32::from(*ch) * 0.72 + 200.0 * 0.28) as u8;
                }
            }
        }
    }
}

/// A side face of a box: its outward normal and its two bottom corners, in
/// the box's frame (units of its half-extents).
type Side = ([f64; 2], [(f64, f64); 2]);

/// A map cell's hash in `0..256`: the ground's grain, fixed to the ground.
fn cell_hash(c: usize, r: usize) -> u32 {
    let h = (c as u32).wrapping_mul(0x9E37_79B1) ^ (r as u32).wrapping_mul(0x85EB_CA77);
    h.wrapping_mul(0xC2B2_AE35) >> 24
}

fn fog_of(table: &[f32], z: f32) -> f32 {
    if !z.is_finite() {
        return table.last().copied().unwrap_or(1.0);
    }
    let k = ((f64::from(z) * FOG_STEP) as usize).min(table.len().saturating_sub(1));
    table.get(k).copied().unwrap_or(0.0)
}

/// Smooth value noise in `[0, 1]` over the plane (a hash lattice with
/// bilinear, smoothstep-weighted interpolation).
fn value_noise(x: f32, y: f32) -> f32 {
    let (xf, yf) = (x.floor(), y.floor());
    let (tx, ty) = (x - xf, y - yf);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (xi, yi) = (xf as i32, yf as i32);
    let h = |i: i32, j: i32| {
        let v = (i as u32).wrapping_mul(0x27D4_EB2D) ^ (j as u32).wrapping_mul(0x1656_67B1);
        (v.wrapping_mul(0x9E37_79B1) >> 8) as f32 / (1u32 << 24) as f32
    };
    let top = h(xi, yi) * (1.0 - sx) + h(xi + 1, yi) * sx;
    let bottom = h(xi, yi + 1) * (1.0 - sx) + h(xi + 1, yi + 1) * sx;
    top * (1.0 - sy) + bottom * sy
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::town::TownId;
    use nalgebra::{Point3, Vector3};

    fn solid(centre: [f64; 2], yaw: f64, half: [f64; 2], z: [f64; 2], class: Class) -> Solid {
        Solid {
            centre,
            yaw,
            half,
            z,
            class,
            colour: [200, 40, 40],
            light: if class == Class::TrafficSign {
                LightState::Red
            } else {
                LightState::NotALight
            },
            glow: false,
        }
    }

    /// Where a ray first meets an upright box (the slab method in the
    /// box's frame), if it does.
    fn hit(s: &Solid, o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let (sn, cs) = s.yaw.sin_cos();
        let rel = [o.x - s.centre[0], o.y - s.centre[1]];
        let lo = [cs * rel[0] + sn * rel[1], -sn * rel[0] + cs * rel[1], o.z];
        let ld = [cs * d.x + sn * d.y, -sn * d.x + cs * d.y, d.z];
        let (mut t0, mut t1) = (0.0f64, f64::MAX);
        let bounds = [
            (-s.half[0], s.half[0]),
            (-s.half[1], s.half[1]),
            (s.z[0], s.z[1]),
        ];
        for a in 0..3 {
            if ld[a].abs() < 1e-15 {
                if lo[a] < bounds[a].0 || lo[a] > bounds[a].1 {
                    return None;
                }
                continue;
            }
            let (ta, tb) = ((bounds[a].0 - lo[a]) / ld[a], (bounds[a].1 - lo[a]) / ld[a]);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
        (t0 <= t1).then_some(t0)
    }

    #[test]
    fn every_pixel_shows_the_nearest_thing_its_ray_meets_in_a_scripted_scene() {
        let town = Town::build(TownId::Town01, 3).unwrap();
        let weather = Weather::ALL[0];
        let cam = Camera::carla100_central();
        let r = Renderer::new(cam, TownId::Town01, &weather);
        // Eastbound on the bottom road, x = 60, in the right lane.
        let pose = Pose {
            x: 60.0,
            y: -2.0,
            yaw: 0.05,
        };
        // A car ahead, turned a little; a pedestrian on the kerb; a pole
        // and a light head beside the road; a box behind the camera that
        // must not show; one the camera is inside the near plane of.
        let scene = [
            solid([72.0, -2.0], 0.2, [2.25, 0.9], [0.0, 1.5], Class::Vehicle),
            solid(
                [68.0, -4.6],
                0.0,
                [0.25, 0.3],
                [0.0, 1.8],
                Class::Pedestrian,
            ),
            solid([80.0, -5.0], 0.0, [0.08, 0.08], [0.0, 4.0], Class::Pole),
            solid(
                [80.0, -4.4],
                0.0,
                [0.2, 0.2],
                [3.0, 4.0],
                Class::TrafficSign,
            ),
            solid([55.0, -2.0], 0.0, [1.0, 1.0], [0.0, 3.0], Class::Vehicle),
            solid([62.2, -2.0], 0.0, [0.3, 3.0], [1.0, 1.2], Class::Other),
        ];
        let statics = buildings(&town);
        let mut frame = Frame::new(&cam);
        r.render(&town, &pose, &[&statics, &scene], 0, &mut frame);
        let mut want = vec![0u8; frame.class.len()];
        let to_cam = cam.to_world(&pose).inverse();
        let mut seen = std::collections::HashSet::new();
        for j in 0..cam.height {
            for i in 0..cam.width {
                let (o, d) = cam.ray(&pose, f64::from(i) + 0.5, f64::from(j) + 0.5);
                let mut best = (f64::MAX, Class::None, LightState::NotALight);
                if d.z < 0.0 {
                    let t = -o.z / d.z;
                    let g = o + d * t;
                    best = (t, town.map.at(g.x, g.y).class(), LightState::NotALight);
                }
                for s in statics.iter().chain(&scene) {
                    // Solids beyond FAR are not drawn (the renderer's rule).
                    let mid = to_cam.transform_point(&Point3::new(
                        s.centre[0],
                        s.centre[1],
                        (s.z[0] + s.z[1]) / 2.0,
                    ));
                    if mid.z > FAR + s.half[0].hypot(s.half[1]) + (s.z[1] - s.z[0]) / 2.0 {
                        continue;
                    }
                    if let Some(t) = hit(s, &o, &d) {
                        // The rasteriser clips at the near plane: depth
                        // along the view, not the ray.
                        let z = t * d.dot(&(cam.to_world(&pose).rotation * Vector3::z()));
                        if t < best.0 && z >= NEAR {
                            best = (t, s.class, s.light);
                        }
                    }
                }
                let k = (j * cam.width + i) as usize;
                seen.insert(best.1);
                want[k] = best.1.id();
                assert_eq!(
                    frame.light[k] == LightState::Red as u8,
                    frame.class[k] == Class::TrafficSign.id(),
                    "({i},{j}): the light state goes with the head"
                );
            }
        }
        // A pixel centre on an edge (of a face, or of a map cell: the
        // ground table holds f32 car coordinates) may fall either way, so a
        // pixel that differs from the ray cast must be beside one that
        // shows what the ray cast found, and such pixels must be few.
        let w = cam.width as usize;
        let mut wrong = 0;
        for (k, (&got, &exp)) in frame.class.iter().zip(&want).enumerate() {
            if got == exp {
                continue;
            }
            wrong += 1;
            let near = [k.wrapping_sub(1), k + 1, k.wrapping_sub(w), k + w];
            assert!(
                near.iter().any(|&m| frame.class.get(m) == Some(&exp)),
                "pixel ({}, {}) shows {got}, the ray cast {exp}, and no neighbour shows {exp}",
                k % w,
                k / w
            );
        }
        assert!(wrong < 500, "{wrong} pixels differ from the ray cast");
        for c in [
            Class::Vehicle,
            Class::Pedestrian,
            Class::Pole,
            Class::TrafficSign,
            Class::Road,
            Class::RoadLine,
            Class::Sidewalk,
            Class::None,
        ] {
            assert!(seen.contains(&c), "{c:?} is in view");
        }
        // What a person checks: the car ahead is just below the horizon,
        // the sky above it, the bar just ahead of the bumper at the bottom.
        assert_eq!(frame.class_at(400, 232), Some(Class::Vehicle));
        assert_eq!(frame.class_at(400, 5), Some(Class::None));
        assert_eq!(frame.class_at(400, 599), Some(Class::Other));
    }

    #[test]
    fn one_pose_gives_one_frame_and_weathers_change_the_colours_not_the_classes() {
        let town = Town::build(TownId::Town02, 3).unwrap();
        let cam = Camera::carla100_central();
        let statics = buildings(&town);
        let pose = Pose {
            x: 40.0,
            y: -2.0,
            yaw: 0.0,
        };
        let frames: Vec<Frame> = Weather::ALL
            .iter()
            .map(|w| {
                let r = Renderer::new(cam, TownId::Town02, w);
                let mut f = Frame::new(&cam);
                r.render(&town, &pose, &[&statics], 7, &mut f);
                f
            })
            .collect();
        let again = {
            let r = Renderer::new(cam, TownId::Town02, &Weather::ALL[2]);
            let mut f = Frame::new(&cam);
            r.render(&town, &pose, &[&statics], 7, &mut f);
            f
        };
        assert_eq!(again, frames[2]);
        for f in &frames[1..] {
            assert_eq!(f.class, frames[0].class);
            assert_ne!(f.rgb, frames[0].rgb);
        }
        // The mean brightness differs: rain is darker than a clear noon.
        let mean =
            |f: &Frame| f.rgb.iter().map(|&v| f64::from(v)).sum::<f64>() / f.rgb.len() as f64;
        assert!(mean(&frames[2]) < mean(&frames[0]) - 5.0);
    }
}
