//! Data collection: the expert drives episodes in the world and each tick
//! is written as CARLA100 writes it.
//!
//! Owns [`Options`] (town, weather, density, seed, noise, cameras, the
//! compact form), [`Collector`] (one town's renderers and buffers, reused
//! across episodes), [`Collector::episode`], which drives one episode and
//! writes `episode_NNNNN/` (all or nothing, through [`OutputDir`]), and
//! [`Recorder`], which writes another driver's episode (the closed loop's)
//! in the same compact form, labelled by the expert: DAgger's data. The
//! files:
//!
//! - `CentralRGB_XXXXX.png` (800 × 600 RGB), `SegCentral_XXXXX.png` (CARLA
//!   0.8's tag in the red channel, as CARLA stores it; the light state of
//!   traffic-light pixels in the green channel, 1 green, 2 yellow, 3 red:
//!   ours), and with `lateral` `LeftRGB_` / `RightRGB_` and `SegLeft_` /
//!   `SegRight_`; in the **compact** form the RGB frames are instead
//!   already cropped and resized to 200 × 88 by the runtime's own
//!   preprocessing (`model::preprocess`, crop `[0, 90, 800, 485]` of 800 ×
//!   600, area resize), rounded to 8 bits, and the segmentation is 200 ×
//!   88 too, each pixel the tag at the centre of the crop's area it
//!   covers (tags cannot be averaged);
//! - `measurements_XXXXX.json`: CARLA 0.8's measurements as the collector
//!   writes them (`MessageToDict`'s camelCase for the protobuf part,
//!   `frameNumber`, `gameTimestamp` in ms, `playerMeasurements` with its
//!   transform, acceleration, `forwardSpeed`, the collision and
//!   intersection fields and `autopilotControl`, `nonPlayerAgents` with
//!   every vehicle, pedestrian and traffic light), then the collector's
//!   own: `directions`, `stop_traffic_lights`, `stop_pedestrian`,
//!   `stop_vehicle`, the expert's `steer`, `throttle`, `brake`,
//!   `hand_brake`, `reverse`, and the applied `steer_noise`,
//!   `throttle_noise`, `brake_noise`. Positions and angles are in CARLA's
//!   left-handed frame (y right, yaw in degrees clockwise), as CARLA100's
//!   are. Zero fields are written, not left out as `MessageToDict` does;
//! - `metadata.json`: CARLA100's episode metadata (`number_of_vehicles`,
//!   `number_of_pedestrian`, `seeds_vehicles`, `seeds_pedestrians`,
//!   `weather`) and ours (`fps`, `town`, `weather_name`, `density`, the
//!   noise flags, the route's length, how the episode ended, `compact`).
//!
//! As the collector does, an episode ends at the goal or at its timeout
//! (the route's length at 5 km/h plus 10 s), ours also at `frames`; one in
//! which the ego car collides is not written (the collector deletes and
//! redoes it): [`CollectError::Collision`], and the caller draws the next
//! attempt. Each episode's draws come from the seed, its number and the
//! attempt alone (a seed sequence, [`child_seed`]: two collections of
//! distinct seeds share no episode), so any split over processes or
//! machines writes the same episodes. Frames are stepped at 10 Hz, CARLA100's rate. The first frame
//! is the car at rest at the route's start (CARLA's 25 frames of the car
//! falling into place have no counterpart here). I/O on every tick: this is
//! a tool, not the vehicle's loop.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::files::{FileError, OutputDir};
use crate::model::contract::{IMAGE_HEIGHT, IMAGE_WIDTH};
use crate::model::manifest::PreprocessingSpec;
use crate::model::preprocess::{Frame as InputFrame, Preprocessor};
use crate::world::camera::{Camera, Mount};
use crate::world::classes::LightState;
use crate::world::draw::{Draw, child_seed, stream};
use crate::world::episode::{Episode, draw_route};
use crate::world::expert::{Decision, Expert, NoiseKind, Noiser};
use crate::world::render::{Frame, Renderer, Solid, buildings};
use crate::world::town::{Town, TownId};
use crate::world::traffic::{Density, On, piece};
use crate::world::vehicle::{Car, Control};
use crate::world::weather::Weather;

/// CARLA100's frame rate, Hz.
pub const FPS: f64 = 10.0;
/// The share of episodes with lateral, and apart from it longitudinal,
/// noise: the collector's `randint(0, 101) < 20`, 20 in 102.
pub const NOISE_SHARE: f64 = 20.0 / 102.0;
/// The shortest route an episode draws, m.
pub const MIN_ROUTE: f64 = 120.0;

/// What to collect.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// The town.
    pub town: TownId,
    /// The weather.
    pub weather: Weather,
    /// The traffic.
    pub density: Density,
    /// The seed every draw comes from.
    pub seed: u64,
    /// The most frames an episode has.
    pub frames: usize,
    /// Inject the collector's noise on this share of episodes (each of
    /// lateral and longitudinal drawn apart; the collector's is
    /// [`NOISE_SHARE`]), or none.
    pub noise: Option<f64>,
    /// Also the ±30° lateral cameras.
    pub lateral: bool,
    /// Write the compact form (200 × 88, preprocessed).
    pub compact: bool,
    /// How the (noisy) expert controls reach the car.
    pub actuation: Actuation,
}

/// How the controls the collector applies reach the ego car.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Actuation {
    /// As they are (CARLA100's collector).
    #[default]
    Direct,
    /// Through the runtime's shaping of an engaged guard's output
    /// ([`crate::control::guard::actuate`]: the pedal rule, the limits table,
    /// the steer and throttle rate limits of the default vehicle config), as
    /// the car receives a policy's controls in the closed loop: the applied
    /// controls (`*_noise`), which the state token's previous controls are
    /// read from, then hold what the runtime would feed back.
    Runtime,
}

impl Actuation {
    /// Its name in files and flags.
    pub const fn name(self) -> &'static str {
        match self {
            Actuation::Direct => "direct",
            Actuation::Runtime => "runtime",
        }
    }

    /// The actuation named `s`.
    pub fn parse(s: &str) -> Option<Actuation> {
        [Actuation::Direct, Actuation::Runtime]
            .into_iter()
            .find(|a| a.name() == s)
    }
}

/// Why an episode was not written.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// The ego car collided (the collector drops such episodes).
    #[error("episode {index} attempt {attempt}: the expert collided at frame {frame}")]
    Collision {
        /// Episode number.
        index: usize,
        /// Attempt.
        attempt: u32,
        /// Frame.
        frame: usize,
    },
    /// No route of at least [`MIN_ROUTE`] could be drawn.
    #[error("episode {index}: no route of at least {MIN_ROUTE} m in {town}")]
    NoRoute {
        /// Episode number.
        index: usize,
        /// Town name.
        town: &'static str,
    },
    /// A file could not be written.
    #[error("{path}: cannot write: {problem}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        problem: String,
    },
    /// The output folder.
    #[error(transparent)]
    Folder(#[from] FileError),
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// At the goal.
    Goal,
    /// Out of time (the route at 5 km/h plus 10 s).
    Timeout,
    /// Out of frames.
    Frames,
}

impl Outcome {
    /// Its name in `metadata.json`.
    pub const fn name(self) -> &'static str {
        match self {
            Outcome::Goal => "goal",
            Outcome::Timeout => "timeout",
            Outcome::Frames => "frame_limit",
        }
    }
}

/// What an episode was.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Its folder.
    pub path: PathBuf,
    /// Frames written.
    pub frames: usize,
    /// How it ended.
    pub outcome: Outcome,
    /// Red lights crossed.
    pub red_lights: u32,
    /// The route's length, m.
    pub route: f64,
    /// Whether lateral and longitudinal noise were on.
    pub noise: (bool, bool),
}

/// One camera of the collector: its renderer, frame and file prefixes.
struct Cam {
    renderer: Renderer,
    frame: Frame,
    rgb: &'static str,
    seg: &'static str,
}

/// The collector of one town and weather.
pub struct Collector {
    town: Town,
    statics: Vec<Solid>,
    cams: Vec<Cam>,
    options: Options,
    pre: Preprocessor,
    input: Vec<f32>,
}

impl Collector {
    /// A collector for `options` (builds the town: allocates, at start).
    pub fn new(options: Options) -> Result<Collector, crate::world::town::TownError> {
        let town = Town::build(options.town, options.seed)?;
        let statics = buildings(&town);
        let central = Camera::carla100_central();
        let mut cams = vec![Cam {
            renderer: Renderer::new(central, options.town, &options.weather),
            frame: Frame::new(&central),
            rgb: "CentralRGB",
            seg: "SegCentral",
        }];
        if options.lateral {
            for (right, rgb, seg) in [
                (false, "LeftRGB", "SegLeft"),
                (true, "RightRGB", "SegRight"),
            ] {
                let cam = Camera {
                    mount: Mount::carla100_lateral(right),
                    ..central
                };
                cams.push(Cam {
                    renderer: Renderer::new(cam, options.town, &options.weather),
                    frame: Frame::new(&cam),
                    rgb,
                    seg,
                });
            }
        }
        let pre = Preprocessor::new(&PreprocessingSpec::carla100(), 800, 600).map_err(|e| {
            crate::world::town::TownError {
                town: options.town.name(),
                what: format!("preprocessing: {e}"),
            }
        })?;
        Ok(Collector {
            town,
            statics,
            cams,
            options,
            pre,
            input: vec![0.0; 3 * IMAGE_WIDTH * IMAGE_HEIGHT],
        })
    }

    /// The town.
    pub fn town(&self) -> &Town {
        &self.town
    }

    /// The seed of episode `index`'s attempt `attempt`.
    fn episode_seed(&self, index: usize, attempt: u32) -> u64 {
        child_seed(self.options.seed, &[index as u64, u64::from(attempt)])
    }

    /// Drive and write episode `index` (attempt `attempt`) into
    /// `out/episode_NNNNN`; `progress` hears of every frame written.
    pub fn episode(
        &mut self,
        out: &Path,
        index: usize,
        attempt: u32,
        progress: &mut dyn FnMut(usize),
    ) -> Result<Summary, CollectError> {
        let seed = self.episode_seed(index, attempt);
        let mut draw = Draw::new(seed, stream::ROUTES);
        let town = &self.town;
        let route = draw_route(town, &mut draw, MIN_ROUTE);
        let route = route.ok_or(CollectError::NoRoute {
            index,
            town: town.id.name(),
        })?;
        let route_length = route.length(town);
        let (vehicles, pedestrians) = self.options.density.counts(self.options.town);
        let share = self.options.noise.unwrap_or(0.0);
        let lateral_noise = draw.chance(share);
        let longitudinal_noise = draw.chance(share);
        let mut lat = Noiser::new(NoiseKind::Lateral, seed);
        let mut lon = Noiser::new(NoiseKind::Longitudinal, seed);
        let mut ep = Episode::new(town, route, vehicles, pedestrians, seed, &self.statics);
        let timeout = route_length / (5.0 / 3.6) + 10.0;
        let target = out.join(format!("episode_{index:05}"));
        let dir = OutputDir::create(&target, &[])?;
        let dt = 1.0 / FPS;
        let mut frame = 0;
        let limits = crate::control::config::Limits::default();
        let mut previous = [0.0f32; 3];
        let outcome = loop {
            let decision = Expert.decide(&ep);
            let mut applied = decision.control;
            if longitudinal_noise {
                applied = lon.apply(ep.time, &applied, ep.ego.speed);
            }
            if lateral_noise {
                applied = lat.apply(ep.time, &applied, ep.ego.speed);
            }
            if self.options.actuation == Actuation::Runtime {
                let wanted = [applied.steer, applied.throttle, applied.brake].map(|v| v as f32);
                previous = crate::control::guard::actuate(&limits, previous, wanted);
                applied = Control {
                    steer: f64::from(previous[0]),
                    throttle: f64::from(previous[1]),
                    brake: f64::from(previous[2]),
                };
            }
            let pose = ep.ego.pose;
            let solids: [&[Solid]; 3] = [
                &self.statics,
                ep.traffic.lights.solids(),
                ep.traffic.solids(),
            ];
            for cam in &mut self.cams {
                cam.renderer
                    .render(town, &pose, &solids, ep.tick, &mut cam.frame);
            }
            for c in &self.cams {
                let cam = CameraFrame {
                    rgb: c.rgb,
                    seg: c.seg,
                    frame: &c.frame,
                };
                let compact = self.options.compact;
                write_frame(
                    dir.path(),
                    frame,
                    cam,
                    compact,
                    &mut self.pre,
                    &mut self.input,
                )?;
            }
            let m = measurements(&ep, frame, &decision, &applied);
            let mpath = dir.path().join(format!("measurements_{frame:05}.json"));
            write_json(&mpath, &m)?;
            progress(frame);
            frame += 1;
            if ep.at_goal() {
                break Outcome::Goal;
            }
            if ep.time >= timeout {
                break Outcome::Timeout;
            }
            if frame >= self.options.frames {
                break Outcome::Frames;
            }
            ep.step(&applied, dt);
            if ep.measurements.collided() {
                return Err(CollectError::Collision {
                    index,
                    attempt,
                    frame,
                });
            }
        };
        let meta = json!({
            "fps": FPS,
            "town": town.id.name(),
            "weather": self.options.weather.id,
            "weather_name": self.options.weather.name,
            "density": self.options.density.name(),
            "number_of_vehicles": vehicles,
            "number_of_pedestrian": pedestrians,
            "seeds_vehicles": seed,
            "seeds_pedestrians": seed,
            "seed": self.options.seed,
            "attempt": attempt,
            "lateral_noise": lateral_noise,
            "longitudinal_noise": longitudinal_noise,
            "noise_share": share,
            "route_length_m": route_length,
            "outcome": outcome.name(),
            "red_lights": ep.measurements.red_lights,
            "compact": self.options.compact,
            "actuation": self.options.actuation.name(),
            "cameras": self.cams.iter().map(|c| c.rgb).collect::<Vec<_>>(),
        });
        write_json(&dir.path().join("metadata.json"), &meta)?;
        dir.commit()?;
        Ok(Summary {
            path: target,
            frames: frame,
            outcome,
            red_lights: ep.measurements.red_lights,
            route: route_length,
            noise: (lateral_noise, longitudinal_noise),
        })
    }
}

/// A drive that is not the expert's (the closed loop's: a policy at the
/// wheel) written as a compact CARLA100 episode: its central camera's
/// frames, each with the labels the expert gives in the state the car is
/// in (the shadow expert) and the controls the car received. DAgger's data
/// (Ross et al. 2011): the states the policy reaches, labelled as the
/// collector would have labelled them there. Unlike the collector's, an
/// episode that ends in a collision is kept, up to its last frame: the
/// frames before it are the states the data lacked.
///
/// The caller owns the folder (the benchmark's episode folder is written
/// all or nothing); this writes into a subfolder it creates. Allocates per
/// frame (a tool's writer, not the vehicle's loop).
pub struct Recorder {
    dir: PathBuf,
    pre: Preprocessor,
    input: Vec<f32>,
    frames: usize,
}

impl Recorder {
    /// The folder a recorder writes in: `dir`, which must not exist yet.
    pub fn create(dir: &Path) -> Result<Recorder, CollectError> {
        std::fs::create_dir(dir).map_err(|e| CollectError::Write {
            path: dir.to_path_buf(),
            problem: format!("cannot create: {e}"),
        })?;
        let central = Camera::carla100_central();
        let pre = Preprocessor::new(
            &PreprocessingSpec::carla100(),
            central.width as usize,
            central.height as usize,
        )
        .map_err(|e| CollectError::Write {
            path: dir.to_path_buf(),
            problem: format!("preprocessing: {e}"),
        })?;
        Ok(Recorder {
            dir: dir.to_path_buf(),
            pre,
            input: vec![0.0; 3 * IMAGE_WIDTH * IMAGE_HEIGHT],
            frames: 0,
        })
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Write the next frame: `image` (the central camera, 800 × 600) of
    /// `ep`, with `label` the expert's decision there and `applied` the
    /// controls the car is under.
    pub fn frame(
        &mut self,
        ep: &Episode<'_>,
        label: &Decision,
        applied: &Control,
        image: &Frame,
    ) -> Result<(), CollectError> {
        let cam = CameraFrame {
            rgb: "CentralRGB",
            seg: "SegCentral",
            frame: image,
        };
        let n = self.frames;
        write_frame(&self.dir, n, cam, true, &mut self.pre, &mut self.input)?;
        let m = measurements(ep, n, label, applied);
        write_json(&self.dir.join(format!("measurements_{n:05}.json")), &m)?;
        self.frames += 1;
        Ok(())
    }

    /// End the episode: `metadata.json`, the caller's fields (`meta`, an
    /// object) with the form's (`fps`, `compact`, `cameras`, `frames`).
    pub fn finish(self, meta: Value) -> Result<usize, CollectError> {
        let mut doc = match meta {
            Value::Object(m) => m,
            _ => serde_json::Map::new(),
        };
        doc.insert("fps".into(), json!(FPS));
        doc.insert("compact".into(), json!(true));
        doc.insert("cameras".into(), json!(["CentralRGB"]));
        doc.insert("frames".into(), json!(self.frames));
        write_json(&self.dir.join("metadata.json"), &Value::Object(doc))?;
        Ok(self.frames)
    }
}

fn write_json(path: &Path, v: &Value) -> Result<(), CollectError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| CollectError::Write {
        path: path.to_path_buf(),
        problem: e.to_string(),
    })?;
    std::fs::write(path, text).map_err(|e| CollectError::Write {
        path: path.to_path_buf(),
        problem: e.to_string(),
    })
}

fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), CollectError> {
    use image::ImageEncoder;
    let fail = |problem: String| CollectError::Write {
        path: path.to_path_buf(),
        problem,
    };
    let file = std::fs::File::create(path).map_err(|e| fail(e.to_string()))?;
    let encoder = image::codecs::png::PngEncoder::new_with_quality(
        std::io::BufWriter::new(file),
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    );
    encoder
        .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| fail(e.to_string()))
}

/// One camera's frame as it is written: its RGB and segmentation file
/// prefixes and the frame.
struct CameraFrame<'a> {
    rgb: &'static str,
    seg: &'static str,
    frame: &'a Frame,
}

/// Write `cam`'s files for frame number `frame`.
fn write_frame(
    dir: &Path,
    frame: usize,
    cam: CameraFrame<'_>,
    compact: bool,
    pre: &mut Preprocessor,
    input: &mut [f32],
) -> Result<(), CollectError> {
    let f = cam.frame;
    let rgb_path = dir.join(format!("{}_{frame:05}.png", cam.rgb));
    if compact {
        let fail = |problem: String| CollectError::Write {
            path: rgb_path.clone(),
            problem,
        };
        pre.run(
            InputFrame {
                width: f.width as usize,
                height: f.height as usize,
                rgb: &f.rgb,
            },
            input,
        )
        .map_err(|e| fail(e.to_string()))?;
        let plane = IMAGE_WIDTH * IMAGE_HEIGHT;
        let mut small = vec![0u8; 3 * plane];
        for k in 0..plane {
            for ch in 0..3 {
                small[3 * k + ch] = (input[ch * plane + k] * 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
        write_png(&rgb_path, IMAGE_WIDTH as u32, IMAGE_HEIGHT as u32, &small)?;
        // Tags cannot be averaged: each output pixel takes the tag at
        // the centre of the crop's area it covers.
        let [left, top, right, bottom] = pre.crop_box();
        let (cw, ch) = (right - left, bottom - top);
        let mut seg = vec![0u8; 3 * plane];
        for i in 0..IMAGE_HEIGHT {
            let y = top + (2 * i + 1) * ch / (2 * IMAGE_HEIGHT);
            for j in 0..IMAGE_WIDTH {
                let x = left + (2 * j + 1) * cw / (2 * IMAGE_WIDTH);
                let src = y * f.width as usize + x;
                let k = 3 * (i * IMAGE_WIDTH + j);
                seg[k] = f.class[src];
                seg[k + 1] = f.light[src];
            }
        }
        write_png(
            &dir.join(format!("{}_{frame:05}.png", cam.seg)),
            IMAGE_WIDTH as u32,
            IMAGE_HEIGHT as u32,
            &seg,
        )?;
        return Ok(());
    }
    write_png(&rgb_path, f.width, f.height, &f.rgb)?;
    let seg: Vec<u8> = f
        .class
        .iter()
        .zip(&f.light)
        .flat_map(|(&c, &l)| [c, l, 0])
        .collect();
    write_png(
        &dir.join(format!("{}_{frame:05}.png", cam.seg)),
        f.width,
        f.height,
        &seg,
    )?;
    Ok(())
}

/// A location and rotation in CARLA's left-handed frame (y right, yaw in
/// degrees clockwise), as `MessageToDict` writes a `Transform`.
fn transform(x: f64, y: f64, z: f64, yaw: f64) -> Value {
    let yaw_deg = -yaw.to_degrees();
    json!({
        "location": {"x": x, "y": -y, "z": z},
        "orientation": {"x": yaw.cos(), "y": -yaw.sin(), "z": 0.0},
        "rotation": {"pitch": 0.0, "roll": 0.0, "yaw": yaw_deg},
    })
}

/// One frame's `measurements_XXXXX.json`.
fn measurements(ep: &Episode<'_>, frame: usize, d: &Decision, applied: &Control) -> Value {
    let e = &ep.ego;
    let (s, c) = e.pose.yaw.sin_cos();
    let a = [
        e.accel * c - e.speed * e.yaw_rate * s,
        e.accel * s + e.speed * e.yaw_rate * c,
    ];
    let m = &ep.measurements;
    let town = ep.town;
    let mut agents = Vec::new();
    let mut id = 1u64;
    for v in &ep.traffic.vehicles {
        let (p, h) = piece(town, v.place.on).at(v.place.s);
        agents.push(json!({
            "id": id,
            "vehicle": {
                "transform": transform(p[0], p[1], 0.0, h),
                "boundingBox": {"extent": {"x": 2.25, "y": 0.95, "z": 0.75}},
                "forwardSpeed": v.speed,
            }
        }));
        id += 1;
    }
    for p in &ep.traffic.pedestrians {
        agents.push(json!({
            "id": id,
            "pedestrian": {
                "transform": transform(p.at[0], p.at[1], 0.0, p.heading),
                "boundingBox": {"extent": {"x": 0.25, "y": 0.25, "z": 0.9}},
                "forwardSpeed": if p.crossing_to.is_some() || p.speed > 0.0 { p.speed } else { 0.0 },
            }
        }));
        id += 1;
    }
    for (lane, l) in town.lanes.iter().enumerate() {
        if let Some(state) = ep.traffic.lights.state(lane, ep.time) {
            let (p, h) = l.piece.at(l.piece.length());
            agents.push(json!({
                "id": id,
                "trafficLight": {
                    "transform": transform(p[0], p[1], 0.0, h),
                    "state": match state {
                        LightState::Green => "GREEN",
                        LightState::Yellow => "YELLOW",
                        _ => "RED",
                    },
                }
            }));
            id += 1;
        }
    }
    let on_connector = matches!(ep.route.pieces[ep.progress], On::Connector(_));
    json!({
        "frameNumber": frame,
        "gameTimestamp": (ep.time * 1000.0).round() as u64,
        "platformTimestamp": (ep.time * 1000.0).round() as u64,
        "playerMeasurements": {
            "transform": transform(e.pose.x, e.pose.y, 0.0, e.pose.yaw),
            "boundingBox": {"extent": {"x": Car::LENGTH / 2.0, "y": Car::WIDTH / 2.0, "z": Car::HEIGHT / 2.0}},
            "acceleration": {"x": a[0], "y": -a[1], "z": 0.0},
            "forwardSpeed": e.speed,
            "collisionVehicles": m.collision_vehicles,
            "collisionPedestrians": m.collision_pedestrians,
            "collisionOther": m.collision_other,
            "intersectionOtherlane": if on_connector { 0.0 } else { m.intersection_otherlane },
            "intersectionOffroad": m.intersection_offroad,
            "autopilotControl": {
                "steer": d.control.steer,
                "throttle": d.control.throttle,
                "brake": d.control.brake,
                "handBrake": false,
                "reverse": false,
            },
        },
        "nonPlayerAgents": agents,
        "directions": f64::from(ep.command()),
        "stop_traffic_lights": d.stop_traffic_lights,
        "stop_pedestrian": d.stop_pedestrian,
        "stop_vehicle": d.stop_vehicle,
        "steer": d.control.steer,
        "throttle": d.control.throttle,
        "brake": d.control.brake,
        "hand_brake": false,
        "reverse": false,
        "steer_noise": applied.steer,
        "throttle_noise": applied.throttle,
        "brake_noise": applied.brake,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(compact: bool) -> Options {
        Options {
            town: TownId::Town02,
            weather: Weather::ALL[1],
            density: Density::Regular,
            seed: 11,
            frames: 12,
            noise: Some(NOISE_SHARE),
            lateral: !compact,
            compact,
            actuation: Actuation::Direct,
        }
    }

    fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
        let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read(e.path()).unwrap(),
                )
            })
            .collect();
        v.sort();
        v
    }

    #[test]
    fn an_episode_is_written_in_carla100s_layout_and_one_seed_writes_it_byte_for_byte_again() {
        let tmp = tempfile::tempdir().unwrap();
        let mut c = Collector::new(options(false)).unwrap();
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        let s = c.episode(&a, 3, 0, &mut |_| {}).unwrap();
        assert_eq!(s.frames, 12);
        assert_eq!(s.outcome, Outcome::Frames);
        let mut c2 = Collector::new(options(false)).unwrap();
        c2.episode(&b, 3, 0, &mut |_| {}).unwrap();
        let (fa, fb) = (
            files(&a.join("episode_00003")),
            files(&b.join("episode_00003")),
        );
        assert_eq!(fa, fb, "one seed, one episode, byte for byte");
        let names: Vec<&str> = fa.iter().map(|f| f.0.as_str()).collect();
        for want in [
            "CentralRGB_00000.png",
            "SegCentral_00011.png",
            "LeftRGB_00005.png",
            "SegRight_00000.png",
            "measurements_00011.json",
            "metadata.json",
        ] {
            assert!(names.contains(&want), "{want} in {names:?}");
        }
        // The runtime's reader takes it.
        let read = crate::io::carla100::Episode::open(a.join("episode_00003")).unwrap();
        assert_eq!(read.frames.len(), 12);
        let m: Value = serde_json::from_slice(
            &fa.iter()
                .find(|f| f.0 == "measurements_00011.json")
                .unwrap()
                .1,
        )
        .unwrap();
        for key in [
            "stop_traffic_lights",
            "stop_pedestrian",
            "stop_vehicle",
            "steer_noise",
            "directions",
            "gameTimestamp",
        ] {
            assert!(m.get(key).is_some(), "{key}");
        }
        assert!(m["playerMeasurements"]["forwardSpeed"].as_f64().unwrap() > 0.0);
        assert_eq!(m["gameTimestamp"], 1100);
        // The segmentation's red channel is CARLA's tag.
        let seg = image::open(a.join("episode_00003/SegCentral_00000.png"))
            .unwrap()
            .to_rgb8();
        assert_eq!(
            seg.get_pixel(400, 599)[0],
            crate::world::classes::Class::Road.id()
        );
        assert_eq!(
            seg.get_pixel(400, 0)[0],
            crate::world::classes::Class::None.id()
        );
        // Another episode number is another episode.
        let s2 = c.episode(&a, 4, 0, &mut |_| {}).unwrap();
        assert_ne!(
            files(&s2.path)
                .iter()
                .find(|f| f.0 == "measurements_00000.json"),
            fa.iter().find(|f| f.0 == "measurements_00000.json")
        );
    }

    /// `(label, applied)` throttle of every frame of episode `index`.
    fn throttles(dir: &Path) -> Vec<(f64, f64)> {
        (0..)
            .map_while(|k| std::fs::read(dir.join(format!("measurements_{k:05}.json"))).ok())
            .map(|b| {
                let m: Value = serde_json::from_slice(&b).unwrap();
                (
                    m["throttle"].as_f64().unwrap(),
                    m["throttle_noise"].as_f64().unwrap(),
                )
            })
            .collect()
    }

    #[test]
    fn the_noise_share_sets_how_many_episodes_are_perturbed_and_seeds_never_repeat() {
        let tmp = tempfile::tempdir().unwrap();
        let summaries = |noise: Option<f64>, to: &str| {
            let mut c = Collector::new(Options {
                noise,
                density: Density::Empty,
                frames: 2,
                ..options(true)
            })
            .unwrap();
            (0..8)
                .map(|k| c.episode(&tmp.path().join(to), k, 0, &mut |_| {}).unwrap())
                .collect::<Vec<_>>()
        };
        assert!(
            summaries(Some(1.0), "all")
                .iter()
                .all(|s| s.noise == (true, true))
        );
        assert!(
            summaries(None, "none")
                .iter()
                .all(|s| s.noise == (false, false))
        );
        let meta: Value = serde_json::from_slice(
            &std::fs::read(tmp.path().join("all/episode_00003/metadata.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(meta["noise_share"], 1.0);
        // Episode 1 of seed 11 is not episode 0 of seed 11 | 1 << 20 (the
        // old `seed ^ index << 20` gave both one seed).
        let c = Collector::new(options(true)).unwrap();
        let other = Collector::new(Options {
            seed: 11 | (1 << 20),
            ..options(true)
        })
        .unwrap();
        assert_ne!(c.episode_seed(1, 0), other.episode_seed(0, 0));
        assert_ne!(c.episode_seed(0, 1), c.episode_seed(1, 0));
    }

    #[test]
    fn runtime_actuation_shapes_the_applied_controls_as_the_guard_does_and_keeps_the_labels() {
        let tmp = tempfile::tempdir().unwrap();
        let run = |actuation: Actuation, to: &str| {
            let mut c = Collector::new(Options {
                actuation,
                noise: None,
                density: Density::Empty,
                frames: 30,
                ..options(true)
            })
            .unwrap();
            c.episode(&tmp.path().join(to), 0, 0, &mut |_| {}).unwrap();
            throttles(&tmp.path().join(to).join("episode_00000"))
        };
        let direct = run(Actuation::Direct, "direct");
        let shaped = run(Actuation::Runtime, "runtime");
        // The expert moves off at full throttle; the car receives it as is...
        assert!(
            direct[0].0 > 0.7 && direct[0].1 == direct[0].0,
            "{direct:?}"
        );
        // ...or through the guard's throttle rise limit, its label unchanged.
        let rate = f64::from(crate::control::config::Limits::default().throttle_rate);
        assert!(shaped[0].0 > 0.7, "{shaped:?}");
        assert!((shaped[0].1 - rate).abs() < 1e-6, "{shaped:?}");
        for w in shaped.windows(2) {
            assert!(w[1].1 <= w[0].1 + rate + 1e-6, "{shaped:?}");
        }
        // It still gets going: by 3 s the throttle reached the expert's.
        assert!(shaped[29].1 > 0.3, "{shaped:?}");
        let meta: Value = serde_json::from_slice(
            &std::fs::read(tmp.path().join("runtime/episode_00000/metadata.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(meta["actuation"], "runtime");
    }

    #[test]
    fn the_compact_form_is_the_runtimes_preprocessing_of_the_full_frame() {
        let tmp = tempfile::tempdir().unwrap();
        let mut c = Collector::new(options(true)).unwrap();
        c.episode(tmp.path(), 0, 0, &mut |_| {}).unwrap();
        let dir = tmp.path().join("episode_00000");
        let small = image::open(dir.join("CentralRGB_00000.png"))
            .unwrap()
            .to_rgb8();
        assert_eq!(small.dimensions(), (200, 88));
        // Rendered again at full size and preprocessed, the same to within
        // rounding.
        let mut full = Collector::new(Options {
            compact: false,
            ..options(true)
        })
        .unwrap();
        full.episode(&tmp.path().join("full"), 0, 0, &mut |_| {})
            .unwrap();
        let big = image::open(tmp.path().join("full/episode_00000/CentralRGB_00000.png"))
            .unwrap()
            .to_rgb8();
        let mut pre = Preprocessor::new(&PreprocessingSpec::carla100(), 800, 600).unwrap();
        let mut input = vec![0.0; 3 * 200 * 88];
        pre.run(
            InputFrame {
                width: 800,
                height: 600,
                rgb: big.as_raw(),
            },
            &mut input,
        )
        .unwrap();
        for (k, px) in small.pixels().enumerate() {
            for ch in 0..3 {
                let want = input[ch * 200 * 88 + k] * 255.0;
                assert!(
                    (f32::from(px[ch]) - want).abs() <= 0.5 + 1e-3,
                    "pixel {k} channel {ch}"
                );
            }
        }
        // The segmentation: the full one's tag and light at the centre of
        // each output pixel's area of the crop [0, 90, 800, 485].
        let seg = image::open(dir.join("SegCentral_00000.png"))
            .unwrap()
            .to_rgb8();
        let big_seg = image::open(tmp.path().join("full/episode_00000/SegCentral_00000.png"))
            .unwrap()
            .to_rgb8();
        assert_eq!(seg.dimensions(), (200, 88));
        for (i, j) in [(0, 0), (43, 100), (87, 199), (60, 13)] {
            let (x, y) = ((2 * j + 1) * 800 / 400, 90 + (2 * i + 1) * 395 / 176);
            assert_eq!(seg.get_pixel(j, i), big_seg.get_pixel(x, y), "({i}, {j})");
        }
        let tags: std::collections::BTreeSet<u8> = seg.pixels().map(|p| p[0]).collect();
        assert!(tags.len() >= 4, "road, lines, sidewalk, sky...: {tags:?}");
    }
}
