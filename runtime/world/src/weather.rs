//! Weathers and lightings: CARLA 0.8's preset ids and names, with the
//! parameters the renderer draws them from.
//!
//! Owns [`Weather`]: six of CARLA's fourteen presets, the four the paper
//! trains in (1 ClearNoon, 3 WetNoon, 6 HardRainNoon, 8 ClearSunset: CARLA100
//! and CoRL2017's training weathers) and the two NoCrash tests as new (10
//! WetSunset, 14 SoftRainSunset). CARLA 0.8's presets are Unreal assets
//! with no public table of numbers; the parameters here are CARLA 0.9's
//! presets of the same names (`LibCarla/source/carla/rpc/WeatherParameters.cpp`:
//! cloudiness, precipitation, puddles, sun altitude, fog, on 0–100 scales),
//! rescaled to 0–1, and ours where 0.9 has none (the sun's azimuth, and
//! SoftRainSunset's numbers, between WetSunset's and a light rain). Pure
//! data; never panics.

/// A weather and lighting.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weather {
    /// CARLA's preset id.
    pub id: u8,
    /// CARLA's preset name.
    pub name: &'static str,
    /// Cloud cover, 0–1.
    pub cloudiness: f64,
    /// Rain, 0–1 (streaks in the camera image, lower visibility).
    pub rain: f64,
    /// Water on the road, 0–1 (darker asphalt that mirrors the sky).
    pub wetness: f64,
    /// The sun's height above the horizon, degrees.
    pub sun_altitude: f64,
    /// The sun's direction on the ground, degrees counter-clockwise from
    /// the world's `x`.
    pub sun_azimuth: f64,
    /// Haze, 0–1.
    pub fog: f64,
}

impl Weather {
    /// The six weathers, in id order.
    pub const ALL: [Weather; 6] = [
        Weather {
            id: 1,
            name: "ClearNoon",
            cloudiness: 0.05,
            rain: 0.0,
            wetness: 0.0,
            sun_altitude: 45.0,
            sun_azimuth: 135.0,
            fog: 0.02,
        },
        Weather {
            id: 3,
            name: "WetNoon",
            cloudiness: 0.05,
            rain: 0.0,
            wetness: 0.5,
            sun_altitude: 45.0,
            sun_azimuth: 135.0,
            fog: 0.03,
        },
        Weather {
            id: 6,
            name: "HardRainNoon",
            cloudiness: 1.0,
            rain: 1.0,
            wetness: 0.9,
            sun_altitude: 45.0,
            sun_azimuth: 135.0,
            fog: 0.07,
        },
        Weather {
            id: 8,
            name: "ClearSunset",
            cloudiness: 0.05,
            rain: 0.0,
            wetness: 0.0,
            sun_altitude: 15.0,
            sun_azimuth: 250.0,
            fog: 0.02,
        },
        Weather {
            id: 10,
            name: "WetSunset",
            cloudiness: 0.05,
            rain: 0.0,
            wetness: 0.5,
            sun_altitude: 15.0,
            sun_azimuth: 250.0,
            fog: 0.02,
        },
        Weather {
            id: 14,
            name: "SoftRainSunset",
            cloudiness: 0.6,
            rain: 0.3,
            wetness: 0.5,
            sun_altitude: 15.0,
            sun_azimuth: 250.0,
            fog: 0.04,
        },
    ];

    /// The training weathers' ids (CARLA100, CoRL2017 and NoCrash train in
    /// these).
    pub const TRAINING: [u8; 4] = [1, 3, 6, 8];
    /// NoCrash's new weathers' ids.
    pub const NEW: [u8; 2] = [10, 14];

    /// The weather with CARLA's id `id`.
    pub fn by_id(id: u8) -> Option<Weather> {
        Weather::ALL.into_iter().find(|w| w.id == id)
    }

    /// The weather of a name or an id (`WetNoon`, `3`; names
    /// case-insensitive).
    pub fn parse(s: &str) -> Option<Weather> {
        if let Ok(id) = s.parse::<u8>() {
            return Weather::by_id(id);
        }
        Weather::ALL
            .into_iter()
            .find(|w| w.name.eq_ignore_ascii_case(s))
    }

    /// The unit vector toward the sun, world frame.
    pub fn sun(&self) -> [f64; 3] {
        let (alt, az) = (
            self.sun_altitude.to_radians(),
            self.sun_azimuth.to_radians(),
        );
        [alt.cos() * az.cos(), alt.cos() * az.sin(), alt.sin()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_six_weathers_are_carlas_training_and_new_ones() {
        let ids: Vec<u8> = Weather::ALL.iter().map(|w| w.id).collect();
        assert_eq!(ids, [1, 3, 6, 8, 10, 14]);
        for id in Weather::TRAINING.iter().chain(&Weather::NEW) {
            assert!(Weather::by_id(*id).is_some());
        }
        assert_eq!(Weather::parse("wetsunset").map(|w| w.id), Some(10));
        assert_eq!(Weather::parse("6").map(|w| w.name), Some("HardRainNoon"));
        assert_eq!(Weather::parse("2"), None);
        let s = Weather::ALL[0].sun();
        assert!(((s[0] * s[0] + s[1] * s[1] + s[2] * s[2]) - 1.0).abs() < 1e-12);
    }
}
