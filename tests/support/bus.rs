//! A simulated vehicle on the bus: encodes speed, driver overrides and the
//! navigation command with the default DBC, counters and checksums.

use statedrive::can_io::RxStore;
use statedrive_can::database::Database;
use statedrive_can::e2e;
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::VehicleMapping;

/// The vehicle side of the bus: encodes speed, overrides and nav frames.
pub struct Vehicle {
    pub db: Database,
    pub map: VehicleMapping,
    counters: [u8; 3],
    pub speed: f64,
    pub nav: u8,
    pub brake_pedal: bool,
}

impl Vehicle {
    pub fn new() -> Vehicle {
        let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
        let map = VehicleMapping::parse(statedrive_can::STATEDRIVE_MAPPING, &db).unwrap();
        Vehicle {
            db,
            map,
            counters: [0; 3],
            speed: 5.0,
            nav: 2,
            brake_pedal: false,
        }
    }

    pub fn frame(&mut self, which: usize) -> CanFrame {
        let map = &self.map;
        let b = [map.speed, map.brake_pedal, map.nav_command][which];
        let m = &self.db.messages()[b.message];
        let mut data = [0u8; 8];
        let p = &mut data[..usize::from(m.dlc)];
        match which {
            0 => {
                map.speed.write(&self.db, p, self.speed).unwrap();
            }
            1 => {
                map.brake_pedal
                    .write(&self.db, p, if self.brake_pedal { 1.0 } else { 0.0 })
                    .unwrap();
            }
            _ => {
                map.nav_command
                    .write(&self.db, p, f64::from(self.nav))
                    .unwrap();
            }
        }
        e2e::protect(m, p, self.counters[which]);
        self.counters[which] = self.counters[which].wrapping_add(1);
        CanFrame::new(m.id, m.extended, p).unwrap()
    }

    /// Send every message once at `t`.
    pub fn send_all(&mut self, rx: &mut RxStore, t: u64) {
        for w in 0..3 {
            let f = self.frame(w);
            rx.handle(&f, t).unwrap();
        }
    }
}
