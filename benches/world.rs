//! Criterion benches of the world, per tick, for CARLA100's 800 × 600
//! central camera: the ground and sky alone, and a whole frame (ground,
//! sky, buildings, rain) driving along Town01's bottom road in a clear and
//! a rainy weather; and 100 ticks of data collection in dense traffic,
//! with the render and without it (what the agents cost). The tick budget
//! is 10 ms (≥ 100 ticks/s on one core, for stepping and the whole
//! render); criterion prints the ticks' rate.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use statedrive::world::camera::{Camera, Pose};
use statedrive::world::render::{Frame, Renderer, buildings};
use statedrive::world::town::{Town, TownId};
use statedrive::world::weather::Weather;

fn frame(c: &mut Criterion) {
    let town = Town::build(TownId::Town01, 1).unwrap();
    let statics = buildings(&town);
    let cam = Camera::carla100_central();
    let empty: Vec<statedrive::world::render::Solid> = Vec::new();
    for (weather, solids) in [
        (Weather::ALL[0], &empty),
        (Weather::ALL[0], &statics),
        (Weather::ALL[2], &statics),
    ] {
        let r = Renderer::new(cam, TownId::Town01, &weather);
        let mut f = Frame::new(&cam);
        let mut x = 20.0;
        let mut tick = 0u64;
        let what = if solids.is_empty() {
            "ground_sky"
        } else {
            "frame"
        };
        c.bench_function(&format!("world/{what}_800x600_{}", weather.name), |b| {
            b.iter(|| {
                x = if x > 170.0 { 20.0 } else { x + 0.5 };
                tick += 1;
                let pose = Pose {
                    x,
                    y: -2.0,
                    yaw: 0.01,
                };
                r.render(&town, black_box(&pose), &[solids], tick, &mut f);
                black_box(&f);
            })
        });
    }
}

/// A whole tick of data collection, as `world collect` runs it: the
/// expert decides, the ego car and the dense traffic step, and the central
/// camera renders everything (buildings, lights, vehicles, pedestrians).
/// Each iteration drives the same 100 ticks (10 s) from one state, 20 s
/// into a route, so that every sample is the same work (stepping one
/// episode on across samples measured wherever the car happened to be);
/// criterion reports the rate in ticks per second.
fn tick(c: &mut Criterion) {
    use criterion::{BatchSize, Throughput};
    use statedrive::world::episode::{Episode, plan};
    use statedrive::world::expert::Expert;
    use statedrive::world::traffic::Density;
    const TICKS: u64 = 100;
    let town = Town::build(TownId::Town01, 1).unwrap();
    let statics = buildings(&town);
    let cam = Camera::carla100_central();
    let r = Renderer::new(cam, TownId::Town01, &Weather::ALL[0]);
    let mut f = Frame::new(&cam);
    let (vehicles, pedestrians) = Density::Dense.counts(TownId::Town01);
    let route = plan(&town, 0, 5.0, 30, 20.0).unwrap();
    let mut start = Episode::new(&town, route, vehicles, pedestrians, 1, &statics);
    for _ in 0..200 {
        let d = Expert.decide(&start);
        start.step(&d.control, 0.1);
    }
    let mut g = c.benchmark_group("world");
    g.sample_size(10).throughput(Throughput::Elements(TICKS));
    // With the camera, and without it (what the world's agents cost).
    for (name, render) in [
        ("ticks_dense_800x600", true),
        ("ticks_dense_no_render", false),
    ] {
        g.bench_function(name, |b| {
            b.iter_batched(
                || start.clone(),
                |mut ep| {
                    for _ in 0..TICKS {
                        let d = Expert.decide(&ep);
                        ep.step(&d.control, 0.1);
                        if render {
                            let solids = [
                                &statics[..],
                                ep.traffic.lights.solids(),
                                ep.traffic.solids(),
                            ];
                            r.render(&town, &ep.ego.pose, &solids, ep.tick, &mut f);
                            black_box(&f);
                        }
                    }
                    ep
                },
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, frame, tick);
criterion_main!(benches);
