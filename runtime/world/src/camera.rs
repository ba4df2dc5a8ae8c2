//! Cameras on the car: where they are mounted, what they see, and the
//! pinhole projection between world points and pixels.
//!
//! Owns [`Mount`] (position and orientation on the car), [`Camera`] (image
//! size and field of view: the intrinsics) and [`Pose`] (a car on the
//! ground), and the two maps a renderer and its tests need: a world point to
//! its pixel ([`Camera::project`]) and a pixel to its ray, or to the ground
//! point it sees ([`Camera::ray`], [`Camera::ground`]); and
//! [`GroundTable`], each pixel's ground point in the car frame, computed
//! once, which is what makes rendering the ground cheap per tick.
//!
//! CARLA100's central camera (carla-simulator/data-collector,
//! `dataset_configurations/coil_training_dataset.py`): 800 × 600, a
//! horizontal field of view of 100°, at (2.0, 0.0, 1.4) m from the car's
//! origin, pitched 15° down (`set_rotation(-15, 0, 0)`); the lateral
//! cameras are the same turned 30° left and right. CARLA's cameras are
//! ideal pinholes with square pixels: focal length `f = (W / 2) / tan(fov /
//! 2)` (335.64 px here), principal point at the image centre `(W / 2, H /
//! 2)`. Pixel `(i, j)` covers `[i, i + 1) × [j, j + 1)`, so its centre is
//! `(i + 0.5, j + 0.5)`. Pure computation; only [`GroundTable::new`]
//! allocates (at start); never panics.

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A car on the ground: position (m) and yaw (rad, counter-clockwise from
/// the world's `x`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// World `x`, m.
    pub x: f64,
    /// World `y`, m.
    pub y: f64,
    /// Heading, rad.
    pub yaw: f64,
}

impl Pose {
    /// The car frame in the world: car coordinates to world coordinates.
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }
}

/// Where a camera sits on the car, in the car frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    /// Position on the car (x forward, y left, z up), m.
    pub position: Vector3<f64>,
    /// Turn to the left, rad (a camera looking right has a negative yaw).
    pub yaw: f64,
    /// Tilt up, rad (looking down is negative).
    pub pitch: f64,
}

impl Mount {
    /// A mount as CARLA 0.8 writes it: `set_position(x, y, z)` in its
    /// left-handed car frame (y right) and `set_rotation(pitch, yaw, roll)`
    /// in degrees, yaw positive to the right. Roll is not used by the data
    /// collector and not supported.
    pub fn carla(x: f64, y: f64, z: f64, pitch_deg: f64, yaw_deg: f64) -> Mount {
        Mount {
            position: Vector3::new(x, -y, z),
            yaw: -yaw_deg.to_radians(),
            pitch: pitch_deg.to_radians(),
        }
    }

    /// CARLA100's central camera: 2.0 m forward, 1.4 m up, 15° down.
    pub fn carla100_central() -> Mount {
        Mount::carla(2.0, 0.0, 1.4, -15.0, 0.0)
    }

    /// CARLA100's lateral cameras: the central one turned 30° to the left
    /// (`LeftRGB`, CARLA yaw −30) or the right (`RightRGB`, +30).
    pub fn carla100_lateral(right: bool) -> Mount {
        Mount::carla(2.0, 0.0, 1.4, -15.0, if right { 30.0 } else { -30.0 })
    }

    /// The optical frame in the car frame: camera coordinates (x right, y
    /// down, z along the view) to car coordinates.
    pub fn isometry(&self) -> Isometry3<f64> {
        // Optical axes in a level, forward-looking camera's car coordinates:
        // x (right) is −y, y (down) is −z, z (view) is +x.
        let optical = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, //
            -1.0, 0.0, 0.0, //
            0.0, -1.0, 0.0,
        ));
        // Turn left by yaw about z, then tilt about the turned y axis: a
        // rotation by −pitch about +y (left) tips the view down for a
        // negative pitch.
        let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), self.yaw)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), -self.pitch);
        Isometry3::from_parts(
            Translation3::from(self.position),
            UnitQuaternion::from_rotation_matrix(&(turn * optical)),
        )
    }
}

/// A pinhole camera: image size, field of view and its mount.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal field of view, rad.
    pub fov: f64,
    /// Where it sits on the car.
    pub mount: Mount,
}

impl Camera {
    /// CARLA100's central RGB camera: 800 × 600, 100°, [`Mount::carla100_central`].
    pub fn carla100_central() -> Camera {
        Camera {
            width: 800,
            height: 600,
            fov: 100f64.to_radians(),
            mount: Mount::carla100_central(),
        }
    }

    /// Focal length, pixels.
    pub fn focal(&self) -> f64 {
        f64::from(self.width) / 2.0 / (self.fov / 2.0).tan()
    }

    /// The principal point (the image centre), pixels.
    pub fn centre(&self) -> (f64, f64) {
        (f64::from(self.width) / 2.0, f64::from(self.height) / 2.0)
    }

    /// Camera coordinates to world coordinates for a car at `pose`.
    pub fn to_world(&self, pose: &Pose) -> Isometry3<f64> {
        pose.isometry() * self.mount.isometry()
    }

    /// The pixel `(u, v)` a world point lands on (continuous coordinates:
    /// pixel `(i, j)` is `[i, i + 1) × [j, j + 1)`), or `None` when it is
    /// behind the camera or closer than 1 cm to its plane. The pixel may lie
    /// outside the image.
    pub fn project(&self, pose: &Pose, world: &Point3<f64>) -> Option<(f64, f64)> {
        let p = self.to_world(pose).inverse_transform_point(world);
        if p.z < 0.01 {
            return None;
        }
        let (f, (cx, cy)) = (self.focal(), self.centre());
        Some((cx + f * p.x / p.z, cy + f * p.y / p.z))
    }

    /// The ray through pixel coordinates `(u, v)`: the camera's centre and a
    /// unit direction, in world coordinates.
    pub fn ray(&self, pose: &Pose, u: f64, v: f64) -> (Point3<f64>, Vector3<f64>) {
        let (f, (cx, cy)) = (self.focal(), self.centre());
        let t = self.to_world(pose);
        let d = Vector3::new((u - cx) / f, (v - cy) / f, 1.0).normalize();
        (t * Point3::origin(), t * d)
    }

    /// The ground point (`z = 0`) seen at `(u, v)`, or `None` for a pixel at
    /// or above the horizon.
    pub fn ground(&self, pose: &Pose, u: f64, v: f64) -> Option<Point3<f64>> {
        let (o, d) = self.ray(pose, u, v);
        if d.z >= -1e-12 {
            return None;
        }
        let t = -o.z / d.z;
        Some(o + d * t)
    }

    /// The image row of the horizon for a car on flat ground (the same for
    /// every column when the camera has no roll).
    pub fn horizon_row(&self) -> f64 {
        self.centre().1 + self.focal() * self.mount.pitch.tan()
    }
}

/// Each pixel's ground point in the car frame, computed once per camera.
///
/// A camera is fixed on the car, so the ground point a pixel sees, in car
/// coordinates, never changes; per tick a renderer only moves it by the
/// car's pose (one 2D rigid transform per pixel) and looks the result up in
/// the town's top-down map. Pixels at or above the horizon hold `None`.
/// Built at start (it allocates `width × height` entries); reading it does
/// not allocate.
#[derive(Debug, Clone)]
pub struct GroundTable {
    width: u32,
    points: Vec<Option<[f32; 2]>>,
}

impl GroundTable {
    /// The table of `camera`, for pixel centres (`i + 0.5`, `j + 0.5`).
    pub fn new(camera: &Camera) -> GroundTable {
        let origin = Pose {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
        };
        let mut points = Vec::with_capacity(camera.width as usize * camera.height as usize);
        for j in 0..camera.height {
            for i in 0..camera.width {
                let g = camera.ground(&origin, f64::from(i) + 0.5, f64::from(j) + 0.5);
                points.push(g.map(|p| [p.x as f32, p.y as f32]));
            }
        }
        GroundTable {
            width: camera.width,
            points,
        }
    }

    /// The image size, pixels.
    pub fn size(&self) -> (u32, u32) {
        (
            self.width,
            (self.points.len() / self.width.max(1) as usize) as u32,
        )
    }

    /// The ground point pixel `(i, j)` sees, in car coordinates (m), or
    /// `None` above the horizon or outside the image.
    pub fn car(&self, i: u32, j: u32) -> Option<[f32; 2]> {
        if i >= self.width {
            return None;
        }
        let k = j as usize * self.width as usize + i as usize;
        self.points.get(k).copied().flatten()
    }

    /// Every pixel's entry, row by row.
    pub fn points(&self) -> &[Option<[f32; 2]>] {
        &self.points
    }

    /// The same point in world coordinates for a car at `pose`.
    pub fn world(&self, pose: &Pose, i: u32, j: u32) -> Option<[f64; 2]> {
        let [x, y] = self.car(i, j)?;
        let (s, c) = pose.yaw.sin_cos();
        let (x, y) = (f64::from(x), f64::from(y));
        Some([pose.x + c * x - s * y, pose.y + s * x + c * y])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const AT_ORIGIN: Pose = Pose {
        x: 0.0,
        y: 0.0,
        yaw: 0.0,
    };

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn carla100s_camera_has_its_documented_intrinsics() {
        let c = Camera::carla100_central();
        assert!(close(c.focal(), 400.0 / 50f64.to_radians().tan(), 1e-12));
        assert!(close(c.focal(), 335.639, 1e-3));
        assert_eq!(c.centre(), (400.0, 300.0));
    }

    #[test]
    fn the_horizon_is_where_the_15_degree_pitch_puts_it() {
        let c = Camera::carla100_central();
        // 300 − f·tan 15° = 210.07: the camera looks down, the horizon rises.
        let want = 300.0 - c.focal() * 15f64.to_radians().tan();
        assert!(close(c.horizon_row(), want, 1e-9));
        assert!(close(want, 210.066, 1e-3));
        // A far point straight ahead at the camera's height lands on it, in
        // the middle column.
        let (u, v) = c.project(&AT_ORIGIN, &Point3::new(1e7, 0.0, 1.4)).unwrap();
        assert!(close(u, 400.0, 1e-6) && close(v, want, 1e-4), "{u} {v}");
        // Nothing at or above the horizon meets the ground.
        assert!(c.ground(&AT_ORIGIN, 400.0, want - 1.0).is_none());
        assert!(c.ground(&AT_ORIGIN, 400.0, want + 1.0).is_some());
    }

    #[test]
    fn a_ground_point_ahead_lands_where_the_geometry_says() {
        let c = Camera::carla100_central();
        // 12 m ahead of the car, 10 m ahead of the camera, 1.4 m below it:
        // seen at atan(1.4 / 10) below level, 15° − that below the axis.
        let below = (1.4f64 / 10.0).atan() - 15f64.to_radians();
        let want_v = 300.0 + c.focal() * below.tan();
        let (u, v) = c.project(&AT_ORIGIN, &Point3::new(12.0, 0.0, 0.0)).unwrap();
        assert!(close(u, 400.0, 1e-9) && close(v, want_v, 1e-9), "{u} {v}");
        // And the pixel's ray meets the ground at that point.
        let g = c.ground(&AT_ORIGIN, u, v).unwrap();
        assert!((g - Point3::new(12.0, 0.0, 0.0)).norm() < 1e-9, "{g}");
    }

    #[test]
    fn a_lane_line_to_the_left_is_left_of_centre_where_the_mount_says() {
        let c = Camera::carla100_central();
        // A line 1.75 m to the left, 10 m ahead of the camera: in camera
        // coordinates x = −1.75, and depth along the tilted axis.
        let (p, s) = (15f64.to_radians(), (1.4f64, 10.0f64));
        let depth = s.1 * p.cos() + s.0 * p.sin();
        let down = s.0 * p.cos() - s.1 * p.sin();
        let want = (
            400.0 - c.focal() * 1.75 / depth,
            300.0 + c.focal() * down / depth,
        );
        let (u, v) = c
            .project(&AT_ORIGIN, &Point3::new(12.0, 1.75, 0.0))
            .unwrap();
        assert!(
            close(u, want.0, 1e-9) && close(v, want.1, 1e-9),
            "{u} {v} {want:?}"
        );
        assert!(u < 400.0);
        // Points behind the camera are not projected.
        assert!(c.project(&AT_ORIGIN, &Point3::new(1.0, 0.0, 1.4)).is_none());
    }

    #[test]
    fn the_pose_moves_and_turns_what_the_camera_sees() {
        let c = Camera::carla100_central();
        // Facing +y from (5, −3): a far point along +y is straight ahead.
        let pose = Pose {
            x: 5.0,
            y: -3.0,
            yaw: std::f64::consts::FRAC_PI_2,
        };
        let (u, v) = c.project(&pose, &Point3::new(5.0, 1e7, 1.4)).unwrap();
        assert!(close(u, 400.0, 1e-6) && close(v, c.horizon_row(), 1e-4));
        // Pixel to ground and back is the identity, anywhere below the horizon.
        for (u, v) in [(10.5, 599.5), (400.0, 450.0), (790.0, 260.0)] {
            let g = c.ground(&pose, u, v).unwrap();
            let (u2, v2) = c.project(&pose, &g).unwrap();
            assert!(
                close(u, u2, 1e-7) && close(v, v2, 1e-7),
                "{u},{v} -> {u2},{v2}"
            );
        }
    }

    #[test]
    fn the_ground_table_is_the_rays_ground_point_moved_by_the_pose() {
        let c = Camera::carla100_central();
        let table = GroundTable::new(&c);
        let pose = Pose {
            x: 120.0,
            y: -40.0,
            yaw: 2.5,
        };
        let horizon = c.horizon_row();
        for (i, j) in [(0, 599), (399, 300), (400, 211), (799, 450), (123, 555)] {
            let (u, v) = (f64::from(i) + 0.5, f64::from(j) + 0.5);
            let want = c.ground(&pose, u, v).unwrap();
            let got = table.world(&pose, i, j).unwrap();
            // f32 car coordinates: within a millimetre up to ~150 m away.
            let err = ((got[0] - want.x).powi(2) + (got[1] - want.y).powi(2)).sqrt();
            assert!(
                err < 1e-3 * (1.0 + want.coords.xy().norm() / 100.0),
                "({i},{j}): {err}"
            );
        }
        // At and above the horizon there is no ground; outside, no pixel.
        assert!(table.car(400, horizon.floor() as u32 - 1).is_none());
        assert!(table.car(0, 0).is_none());
        assert!(table.car(800, 599).is_none() && table.car(0, 600).is_none());
    }

    #[test]
    fn the_lateral_cameras_look_30_degrees_aside() {
        let mut right = Camera::carla100_central();
        right.mount = Mount::carla100_lateral(true);
        let mut left = right;
        left.mount = Mount::carla100_lateral(false);
        // A far point 30° to the right (negative y in the car frame) at the
        // camera's height is in the middle of the right camera's image.
        let a = (-30f64).to_radians();
        let far = Point3::new(2.0 + 1e7 * a.cos(), 1e7 * a.sin(), 1.4);
        let (u, v) = right.project(&AT_ORIGIN, &far).unwrap();
        assert!(close(u, 400.0, 1e-5) && close(v, right.horizon_row(), 1e-4));
        // The left camera sees a far point straight ahead right of its
        // centre: 30° aside in a view tilted 15°, so at f · tan 30° / cos 15°.
        let (u, _) = left
            .project(&AT_ORIGIN, &Point3::new(1e7, 0.0, 1.4))
            .unwrap();
        let (t, p) = (30f64.to_radians(), 15f64.to_radians());
        assert!(
            close(u, 400.0 + left.focal() * t.tan() / p.cos(), 1e-3),
            "{u}"
        );
    }
}
