//! Criterion bench of the world's ground pass: the segmentation of an
//! 800 × 600 CARLA100 central camera over a straight road, per tick (one
//! rigid transform and one map lookup per pixel). The frame budget is
//! 10 ms (≥ 100 ticks/s on one core, for stepping and the whole render).
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use statedrive::world::camera::{Camera, GroundTable, Pose};
use statedrive::world::classes::Class;
use statedrive::world::map::{GroundMap, render_ground};

fn ground(c: &mut Criterion) {
    let cam = Camera::carla100_central();
    let table = GroundTable::new(&cam);
    let mut map = GroundMap::new([-50.0, -30.0], 0.05, 4000, 1200, Class::None).unwrap();
    map.fill_rect([-50.0, -6.5], [150.0, 6.5], Class::Sidewalk);
    map.fill_rect([-50.0, -3.5], [150.0, 3.5], Class::Road);
    map.fill_rect([-50.0, -0.075], [150.0, 0.075], Class::RoadLine);
    let mut out = vec![Class::None; 800 * 600];
    let mut x = 0.0;
    c.bench_function("world/ground_800x600", |b| {
        b.iter(|| {
            // The car moves a little each tick, so nothing is cached.
            x = (x + 0.5) % 50.0;
            let pose = Pose {
                x,
                y: -1.75,
                yaw: 0.01,
            };
            render_ground(&table, &map, black_box(&pose), &mut out);
            black_box(&out);
        })
    });
}

criterion_group!(benches, ground);
criterion_main!(benches);
