//! The semantic classes the world's segmentation camera writes: CARLA 0.8's
//! tags, so that CARLA100-format segmentation means what CARLA's does.
//!
//! Owns [`Class`] (the tag of a pixel, CARLA 0.8's ids 0–12), its
//! CityScapes colour as CARLA 0.8's client shows it
//! (`carla/image_converter.py`, `labels_to_cityscapes_palette`), and
//! [`LightState`], which the world adds for traffic-light pixels. CARLA 0.8
//! stores the tag in the red channel of its segmentation image. Its tags
//! have no traffic-light class: the world tags light heads `TrafficSigns`
//! (12), the nearest, and keeps their state apart. Pure data; never panics.

/// A pixel's semantic tag, CARLA 0.8's id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Class {
    /// Nothing (the sky).
    None = 0,
    /// Buildings.
    Building = 1,
    /// Fences.
    Fence = 2,
    /// Other.
    Other = 3,
    /// Pedestrians.
    Pedestrian = 4,
    /// Poles (traffic-light posts).
    Pole = 5,
    /// Road markings.
    RoadLine = 6,
    /// Road surface.
    Road = 7,
    /// Sidewalks (kerbs included).
    Sidewalk = 8,
    /// Vegetation.
    Vegetation = 9,
    /// Vehicles.
    Vehicle = 10,
    /// Walls.
    Wall = 11,
    /// Traffic signs and traffic-light heads.
    TrafficSign = 12,
}

impl Class {
    /// Every class, in id order.
    pub const ALL: [Class; 13] = [
        Class::None,
        Class::Building,
        Class::Fence,
        Class::Other,
        Class::Pedestrian,
        Class::Pole,
        Class::RoadLine,
        Class::Road,
        Class::Sidewalk,
        Class::Vegetation,
        Class::Vehicle,
        Class::Wall,
        Class::TrafficSign,
    ];

    /// CARLA 0.8's id.
    pub const fn id(self) -> u8 {
        self as u8
    }

    /// The class with CARLA 0.8's id `id`.
    pub fn from_id(id: u8) -> Option<Class> {
        Class::ALL.get(usize::from(id)).copied()
    }

    /// CARLA 0.8's name (`labels_to_cityscapes_palette`'s comments).
    pub const fn name(self) -> &'static str {
        match self {
            Class::None => "None",
            Class::Building => "Buildings",
            Class::Fence => "Fences",
            Class::Other => "Other",
            Class::Pedestrian => "Pedestrians",
            Class::Pole => "Poles",
            Class::RoadLine => "RoadLines",
            Class::Road => "Roads",
            Class::Sidewalk => "Sidewalks",
            Class::Vegetation => "Vegetation",
            Class::Vehicle => "Vehicles",
            Class::Wall => "Walls",
            Class::TrafficSign => "TrafficSigns",
        }
    }

    /// The colour CARLA 0.8's client paints the class (RGB).
    pub const fn colour(self) -> [u8; 3] {
        match self {
            Class::None => [0, 0, 0],
            Class::Building => [70, 70, 70],
            Class::Fence => [190, 153, 153],
            Class::Other => [72, 0, 90],
            Class::Pedestrian => [220, 20, 60],
            Class::Pole => [153, 153, 153],
            Class::RoadLine => [157, 234, 50],
            Class::Road => [128, 64, 128],
            Class::Sidewalk => [244, 35, 232],
            Class::Vegetation => [107, 142, 35],
            Class::Vehicle => [0, 0, 255],
            Class::Wall => [102, 102, 156],
            Class::TrafficSign => [220, 220, 0],
        }
    }
}

/// The state of a traffic light, kept for its head's pixels (CARLA 0.8's
/// segmentation has no such channel: the world writes it beside the tag).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum LightState {
    /// Not a traffic-light pixel.
    NotALight = 0,
    /// Green.
    Green = 1,
    /// Yellow.
    Yellow = 2,
    /// Red.
    Red = 3,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_carla_08s_and_round_trip() {
        for (i, c) in Class::ALL.iter().enumerate() {
            assert_eq!(usize::from(c.id()), i);
            assert_eq!(Class::from_id(c.id()), Some(*c));
        }
        assert_eq!(Class::from_id(13), None);
        assert_eq!(Class::Road.id(), 7);
        assert_eq!(Class::RoadLine.id(), 6);
        assert_eq!(Class::Sidewalk.id(), 8);
        assert_eq!(Class::Vehicle.id(), 10);
        assert_eq!(Class::Pedestrian.id(), 4);
    }

    #[test]
    fn colours_tell_every_class_apart() {
        let mut seen: Vec<[u8; 3]> = Class::ALL.iter().map(|c| c.colour()).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), Class::ALL.len());
        assert_eq!(Class::Road.colour(), [128, 64, 128]);
    }
}
