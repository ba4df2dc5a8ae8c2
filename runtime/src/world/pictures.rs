//! The world's pictures, for a person to look at: one scene with its
//! segmentation and the town's map (`statedrive world show`), and every
//! weather in both towns (`statedrive world gallery`). The command writes
//! the PNG; this module draws it. Allocates (a picture); no I/O, no clock;
//! never panics.

use image::RgbImage;
use image::imageops::{FilterType, resize};

use crate::world::camera::Camera;
use crate::world::classes::Class;
use crate::world::episode::{Episode, plan};
use crate::world::expert::Expert;
use crate::world::map::Surface;
use crate::world::render::{Frame, Renderer, buildings};
use crate::world::town::{Town, TownError, TownId};
use crate::world::traffic::{Density, piece};
use crate::world::weather::Weather;

/// A picture that could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PictureError {
    /// The town would not build.
    #[error(transparent)]
    Town(#[from] TownError),
    /// The town has no route of 300 m to show.
    #[error("no route of 300 m in the town")]
    NoRoute,
    /// A rendered frame was not the camera's size.
    #[error("a rendered frame is not the camera's size")]
    FrameSize,
}

/// `world show`'s picture: the central camera and its segmentation after
/// the expert has driven `seconds` of a route of at least 300 m (chosen by
/// the seed) in `town` under `weather` and `density`, above a top-down map
/// of the town (0.5 m a pixel, y up) with the route (blue), the car's path
/// (amber), the vehicles (blue squares), the pedestrians (red) and the car
/// (yellow); and whether the car collided on the way.
pub fn scene(
    town_id: TownId,
    weather: &Weather,
    density: Density,
    seed: u64,
    seconds: f64,
) -> Result<(RgbImage, bool), PictureError> {
    let town = Town::build(town_id, seed)?;
    let statics = buildings(&town);
    let route = (0..town.lanes.len())
        .flat_map(|a| (0..town.lanes.len()).map(move |b| (a, b)))
        .skip((seed as usize * 7919) % (town.lanes.len() * town.lanes.len()))
        .find_map(|(a, b)| plan(&town, a, 5.0, b, 20.0).filter(|r| r.length(&town) > 300.0))
        .ok_or(PictureError::NoRoute)?;
    let (vehicles, pedestrians) = density.counts(town_id);
    let mut ep = Episode::new(&town, route.clone(), vehicles, pedestrians, seed, &statics);
    let mut path = vec![[ep.ego.pose.x, ep.ego.pose.y]];
    for _ in 0..(seconds * 10.0) as usize {
        let d = Expert.decide(&ep);
        ep.step(&d.control, 0.1);
        path.push([ep.ego.pose.x, ep.ego.pose.y]);
    }
    let cam = Camera::carla100_central();
    let r = Renderer::new(cam, town_id, weather);
    let mut f = Frame::new(&cam);
    r.render(
        &town,
        &ep.ego.pose,
        &[&statics, ep.traffic.lights.solids(), ep.traffic.solids()],
        ep.tick,
        &mut f,
    );
    // The top-down map, 0.5 m a pixel, y up.
    let (lo, hi) = town.map.extent();
    let scale = 2.0;
    let (mw, mh) = (
        ((hi[0] - lo[0]) * scale) as u32,
        ((hi[1] - lo[1]) * scale) as u32,
    );
    let width = (2 * cam.width).max(mw);
    let mut sheet = RgbImage::new(width, cam.height + mh);
    for j in 0..cam.height {
        for i in 0..cam.width {
            let k = (j * cam.width + i) as usize;
            let px = [f.rgb[3 * k], f.rgb[3 * k + 1], f.rgb[3 * k + 2]];
            sheet.put_pixel(i, j, image::Rgb(px));
            let c = Class::from_id(f.class[k]).unwrap_or(Class::None);
            sheet.put_pixel(cam.width + i, j, image::Rgb(c.colour()));
        }
    }
    let to_px = |p: [f64; 2]| -> Option<(u32, u32)> {
        let x = (p[0] - lo[0]) * scale;
        let y = (hi[1] - p[1]) * scale;
        (x >= 0.0 && y >= 0.0 && x < f64::from(mw) && y < f64::from(mh))
            .then(|| (x as u32, cam.height + y as u32))
    };
    for y in 0..mh {
        for x in 0..mw {
            let wx = lo[0] + (f64::from(x) + 0.5) / scale;
            let wy = hi[1] - (f64::from(y) + 0.5) / scale;
            let c = match town.map.at(wx, wy) {
                Surface::Asphalt => [70, 70, 74],
                Surface::LaneLine | Surface::StopLine | Surface::Crossing => [230, 230, 230],
                Surface::Kerb | Surface::Pavement => [170, 165, 155],
                Surface::Footprint => [120, 90, 80],
                Surface::Grass => [90, 125, 60],
                Surface::Void => [0, 0, 0],
            };
            sheet.put_pixel(x, cam.height + y, image::Rgb(c));
        }
    }
    let dot = |p: [f64; 2], r: i64, c: [u8; 3], sheet: &mut RgbImage| {
        if let Some((x, y)) = to_px(p) {
            for dy in -r..=r {
                for dx in -r..=r {
                    let (px, py) = (i64::from(x) + dx, i64::from(y) + dy);
                    if px >= 0
                        && py >= i64::from(cam.height)
                        && px < i64::from(mw)
                        && py < i64::from(cam.height + mh)
                    {
                        sheet.put_pixel(px as u32, py as u32, image::Rgb(c));
                    }
                }
            }
        }
    };
    for &on in &route.pieces {
        let pc = piece(&town, on);
        let n = (pc.length() * scale) as usize + 1;
        for k in 0..=n {
            dot(
                pc.at(pc.length() * k as f64 / n as f64).0,
                0,
                [60, 140, 255],
                &mut sheet,
            );
        }
    }
    for p in &path {
        dot(*p, 1, [255, 200, 0], &mut sheet);
    }
    for v in &ep.traffic.vehicles {
        dot(
            piece(&town, v.place.on).at(v.place.s).0,
            3,
            [0, 0, 255],
            &mut sheet,
        );
    }
    for p in &ep.traffic.pedestrians {
        dot(p.at, 1, [220, 20, 60], &mut sheet);
    }
    dot([ep.ego.pose.x, ep.ego.pose.y], 4, [255, 255, 0], &mut sheet);
    Ok((sheet, ep.measurements.collided()))
}

/// `world gallery`'s picture: every weather in both towns, the central
/// camera and its segmentation at 320 × 240 each after the expert has
/// driven `seconds` in regular traffic: a row per weather
/// ([`Weather::ALL`]), columns Town01 RGB, segmentation, Town02 RGB,
/// segmentation.
pub fn gallery(seed: u64, seconds: f64) -> Result<RgbImage, PictureError> {
    let (tw, th) = (320u32, 240u32);
    let mut sheet = RgbImage::new(4 * tw, Weather::ALL.len() as u32 * th);
    for (t, town_id) in TownId::ALL.into_iter().enumerate() {
        let town = Town::build(town_id, seed)?;
        let statics = buildings(&town);
        let route = (0..town.lanes.len())
            .find_map(|a| {
                plan(&town, a, 5.0, (a + 7) % town.lanes.len(), 20.0)
                    .filter(|r| r.length(&town) > 300.0)
            })
            .ok_or(PictureError::NoRoute)?;
        let (vehicles, pedestrians) = Density::Regular.counts(town_id);
        let mut ep = Episode::new(&town, route, vehicles, pedestrians, seed, &statics);
        for _ in 0..(seconds * 10.0) as usize {
            let d = Expert.decide(&ep);
            ep.step(&d.control, 0.1);
        }
        let cam = Camera::carla100_central();
        for (w, weather) in Weather::ALL.iter().enumerate() {
            let r = Renderer::new(cam, town_id, weather);
            let mut f = Frame::new(&cam);
            let solids = [
                &statics[..],
                ep.traffic.lights.solids(),
                ep.traffic.solids(),
            ];
            r.render(&town, &ep.ego.pose, &solids, ep.tick, &mut f);
            let rgb = RgbImage::from_raw(cam.width, cam.height, f.rgb.clone())
                .ok_or(PictureError::FrameSize)?;
            let seg: Vec<u8> = f
                .class
                .iter()
                .flat_map(|&c| Class::from_id(c).unwrap_or(Class::None).colour())
                .collect();
            let seg =
                RgbImage::from_raw(cam.width, cam.height, seg).ok_or(PictureError::FrameSize)?;
            let (x, y) = (2 * t as u32 * tw, w as u32 * th);
            image::imageops::replace(
                &mut sheet,
                &resize(&rgb, tw, th, FilterType::Triangle),
                i64::from(x),
                i64::from(y),
            );
            image::imageops::replace(
                &mut sheet,
                &resize(&seg, tw, th, FilterType::Nearest),
                i64::from(x + tw),
                i64::from(y),
            );
        }
    }
    Ok(sheet)
}
