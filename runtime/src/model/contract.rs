//! The export → runtime contract in types: the fixed sizes, the high-level
//! commands, and the I/O names and shapes of every bundle part.
//!
//! Owns the constants that size every buffer of the runtime, so a bundle
//! whose shapes differ is refused at start instead of being resized on the
//! tick. The names are the exporter's (`statedrive_export.bundle.part_io`):
//! the same names for the same things on both sides. Pure data; no I/O, no
//! allocation, never panics.

use core::fmt;

/// Model input width in pixels (the paper's 200 × 88).
pub const IMAGE_WIDTH: usize = 200;
/// Model input height in pixels.
pub const IMAGE_HEIGHT: usize = 88;
/// Values in the model input tensor `[1, 3, 88, 200]`.
pub const IMAGE_LEN: usize = 3 * IMAGE_HEIGHT * IMAGE_WIDTH;
/// Visual tokens N (the 4 × 18 feature map).
pub const TOKENS: usize = 72;
/// Width C of a visual token (backbone channels).
pub const FEATURE_DIM: usize = 64;
/// Transformer width D.
pub const DIM: usize = 64;
/// Tokens in a stage's sequence: the state token and the N visual tokens.
pub const SEQ_LEN: usize = TOKENS + 1;
/// Scalars of the state token: speed, steer, throttle, brake.
pub const STATE_LEN: usize = 4;
/// Stop intentions: traffic light, pedestrian, vehicle.
pub const STOP_LEN: usize = 3;
/// Controls: steer, throttle, brake.
pub const CONTROL_LEN: usize = 3;
/// Current supported bundle format version.
pub const FORMAT_VERSION: u32 = 1;
/// The `format` field of a bundle manifest.
pub const FORMAT: &str = "statedrive-bundle";

/// Rows of the backbone's feature map (token `h * GRID_COLS + w`).
pub const GRID_ROWS: usize = 4;
/// Columns of the backbone's feature map.
pub const GRID_COLS: usize = 18;
const _: () = assert!(GRID_ROWS * GRID_COLS == TOKENS);

/// Where the tokens lie in the model's input: an unpadded conv stack puts
/// token `(h, w)`'s receptive field centre at `first + stride · (w, h)`
/// pixels (continuous coordinates: pixel `i` spans `[i, i + 1)`), and its
/// field spans `field` pixels. The paper's backbone (kernels 5, 5, 5, 3, 3,
/// strides 2, 2, 2, 1, 1) gives 30.5, 8 and 61: the 4 × 18 centres run from
/// 30.5 to 166.5 across and 30.5 to 54.5 down, not over the whole input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TokenGrid {
    /// Token (0, 0)'s centre, pixels from the input's left and top edges.
    pub first: f64,
    /// Pixels between neighbouring tokens' centres.
    pub stride: f64,
    /// Pixels one token sees, across.
    pub field: f64,
}

impl TokenGrid {
    /// The paper's backbone.
    pub const PAPER: TokenGrid = TokenGrid {
        first: 30.5,
        stride: 8.0,
        field: 61.0,
    };

    /// The grid of unpadded convolutions with these kernels and strides
    /// (first layer first), or `None` when the two lists differ in length,
    /// are empty or hold a zero.
    pub fn of_convs(kernels: &[usize], strides: &[usize]) -> Option<TokenGrid> {
        if kernels.is_empty()
            || kernels.len() != strides.len()
            || kernels.iter().chain(strides).any(|&v| v == 0)
        {
            return None;
        }
        let (mut jump, mut first, mut field) = (1.0, 0.5, 1.0);
        for (&k, &s) in kernels.iter().zip(strides) {
            let half = (k as f64 - 1.0) / 2.0;
            first += half * jump;
            field += (k as f64 - 1.0) * jump;
            jump *= s as f64;
        }
        Some(TokenGrid {
            first,
            stride: jump,
            field,
        })
    }

    /// Token `token`'s centre in the model's input, `(x, y)` pixels.
    pub fn centre(&self, token: usize) -> (f64, f64) {
        let (h, w) = (token / GRID_COLS, token % GRID_COLS);
        (
            self.first + self.stride * w as f64,
            self.first + self.stride * h as f64,
        )
    }
}

/// The state token's scalars, in input order (speed in m/s).
pub const STATE_ORDER: [&str; STATE_LEN] = ["speed", "steer", "throttle", "brake"];
/// The CCM's inputs, in order.
pub const CCM_INPUT_ORDER: [&str; 4] = ["steer", "throttle", "brake", "speed"];
/// Stage 1's stop outputs, in order.
pub const STOP_ORDER: [&str; STOP_LEN] = ["traffic_light", "pedestrian", "vehicle"];
/// Stage 2's control outputs, in order.
pub const CONTROL_ORDER: [&str; CONTROL_LEN] = ["steer", "throttle", "brake"];

/// A high-level navigation command, with its CARLA `directions` code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Command {
    /// Follow the lane (CARLA code 2).
    FollowLane = 2,
    /// Turn left at the next intersection (3).
    Left = 3,
    /// Turn right at the next intersection (4).
    Right = 4,
    /// Go straight at the next intersection (5).
    Straight = 5,
}

impl Command {
    /// Every command, in branch order.
    pub const ALL: [Command; 4] = [
        Command::FollowLane,
        Command::Left,
        Command::Right,
        Command::Straight,
    ];

    /// The bundle's name for the command (`follow_lane`, `left`, ...).
    pub const fn name(self) -> &'static str {
        match self {
            Command::FollowLane => "follow_lane",
            Command::Left => "left",
            Command::Right => "right",
            Command::Straight => "straight",
        }
    }

    /// The CARLA `directions` code (2–5).
    pub const fn code(self) -> u8 {
        self as u8
    }

    /// Index in [`Command::ALL`] (0–3).
    pub const fn index(self) -> usize {
        self as usize - 2
    }

    /// The command named `name`, if any.
    pub fn from_name(name: &str) -> Option<Command> {
        Command::ALL.into_iter().find(|c| c.name() == name)
    }

    /// The command with CARLA code `code`, if any.
    pub fn from_code(code: u8) -> Option<Command> {
        Command::ALL.into_iter().find(|c| c.code() == code)
    }
}

impl fmt::Display for Command {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What a bundle file is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// `backbone.onnx`: image → features.
    Backbone,
    /// `ccm.onnx`: (steer, throttle, brake, speed) → next speed.
    Ccm,
    /// `<command>/stage1.onnx`: features, state → seq, stop, attention.
    Stage1,
    /// `<command>/stage2.onnx`: seq → controls, attention.
    Stage2,
}

impl Role {
    /// The manifest's name of the role.
    pub const fn name(self) -> &'static str {
        match self {
            Role::Backbone => "backbone",
            Role::Ccm => "ccm",
            Role::Stage1 => "stage1",
            Role::Stage2 => "stage2",
        }
    }
}

/// A named float32 tensor with a fixed shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// The ONNX graph input or output name.
    pub name: &'static str,
    /// The fixed shape, batch 1 first.
    pub shape: &'static [usize],
}

const fn spec(name: &'static str, shape: &'static [usize]) -> TensorSpec {
    TensorSpec { name, shape }
}

const BACKBONE_IN: [TensorSpec; 1] = [spec("image", &[1, 3, IMAGE_HEIGHT, IMAGE_WIDTH])];
const BACKBONE_OUT: [TensorSpec; 1] = [spec("features", &[1, TOKENS, FEATURE_DIM])];
const CCM_IN: [TensorSpec; 1] = [spec("ccm_input", &[1, 4])];
const CCM_OUT: [TensorSpec; 1] = [spec("next_speed", &[1, 1])];
const STAGE1_IN: [TensorSpec; 2] = [
    spec("features", &[1, TOKENS, FEATURE_DIM]),
    spec("state", &[1, STATE_LEN]),
];
const STAGE1_OUT: [TensorSpec; 3] = [
    spec("seq", &[1, SEQ_LEN, DIM]),
    spec("stop", &[1, STOP_LEN]),
    spec("attention", &[1, TOKENS]),
];
const STAGE2_IN: [TensorSpec; 1] = [spec("seq", &[1, SEQ_LEN, DIM])];
const STAGE2_OUT: [TensorSpec; 2] = [
    spec("controls", &[1, CONTROL_LEN]),
    spec("attention", &[1, TOKENS]),
];

/// The fixed inputs and outputs of a part with the given role.
pub const fn part_io(role: Role) -> (&'static [TensorSpec], &'static [TensorSpec]) {
    match role {
        Role::Backbone => (&BACKBONE_IN, &BACKBONE_OUT),
        Role::Ccm => (&CCM_IN, &CCM_OUT),
        Role::Stage1 => (&STAGE1_IN, &STAGE1_OUT),
        Role::Stage2 => (&STAGE2_IN, &STAGE2_OUT),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_codes_and_names_round_trip() {
        for c in Command::ALL {
            assert_eq!(Command::from_code(c.code()), Some(c));
            assert_eq!(Command::from_name(c.name()), Some(c));
            assert_eq!(Command::ALL[c.index()], c);
        }
        assert_eq!(Command::FollowLane.code(), 2);
        assert_eq!(Command::Straight.code(), 5);
        assert_eq!(Command::from_code(0), None);
        assert_eq!(Command::from_name("u_turn"), None);
    }
}

#[cfg(test)]
mod grid_tests {
    use super::*;

    #[test]
    fn the_papers_backbone_puts_its_tokens_centres_at_30_5_plus_8_per_token() {
        let g = TokenGrid::of_convs(&[5, 5, 5, 3, 3], &[2, 2, 2, 1, 1]).unwrap();
        assert_eq!(g, TokenGrid::PAPER);
        assert_eq!(g.centre(0), (30.5, 30.5));
        assert_eq!(g.centre(GRID_COLS - 1), (166.5, 30.5));
        assert_eq!(g.centre(TOKENS - 1), (166.5, 54.5));
        // The last centre plus half a field stays inside the input it saw:
        // the output size of the stack is exactly 18 x 4.
        assert!(g.centre(TOKENS - 1).0 + g.field / 2.0 <= IMAGE_WIDTH as f64);
        assert!(g.centre(TOKENS - 1).1 + g.field / 2.0 <= IMAGE_HEIGHT as f64);
        assert_eq!(TokenGrid::of_convs(&[5], &[2, 1]), None);
        assert_eq!(TokenGrid::of_convs(&[], &[]), None);
        assert_eq!(TokenGrid::of_convs(&[0], &[1]), None);
        // One 1x1 layer: every pixel is its own token.
        assert_eq!(
            TokenGrid::of_convs(&[1], &[1]),
            Some(TokenGrid {
                first: 0.5,
                stride: 1.0,
                field: 1.0
            })
        );
    }
}
