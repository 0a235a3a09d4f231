//! Model configurations, selectable by name and stored with every checkpoint.

use serde::{Deserialize, Serialize};

/// Where each part of a query point's channels starts ([`NetConfig::query_dim`]). The
/// dataset, inference, the model and the loss all read and write queries by these.
pub mod query_channel {
    /// Position (3), then normal (3), in the object frame.
    pub const POSITION: usize = 0;
    /// The input field's contact flag `c` (1), with [`super::NetConfig::query_field`].
    pub const FIELD: usize = 6;
    /// The input field's `y` (3), on the canonical hand.
    pub const FIELD_Y: usize = FIELD + 1;
    /// The input field's `d` (1), metres.
    pub const FIELD_D: usize = FIELD_Y + 3;
    /// The fraction of the point's neighbours with a correspondence (1), with
    /// [`super::NetConfig::neighbours`].
    pub const NEIGHBOURS: usize = FIELD_D + 1;
    /// The neighbours' mean `y` (3).
    pub const NEIGHBOURS_Y: usize = NEIGHBOURS + 1;
    /// The neighbours' mean `d` (1), metres.
    pub const NEIGHBOURS_D: usize = NEIGHBOURS_Y + 3;
    /// One past the last channel.
    pub const END: usize = NEIGHBOURS_D + 1;
}

/// Widths and sizes of a [`crate::TemporalPointAE`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct NetConfig {
    /// Name of the configuration (`paper`, `small`, `tiny`, or a user's).
    pub name: String,
    /// Per-point input channels: x (3), c (1), y (3), d (1), n (3).
    pub input_dim: usize,
    /// Widths `a` of the four encoder blocks (the last is global).
    pub encoder_widths: [usize; 4],
    /// Hidden size of each direction of the encoder GRU.
    pub encoder_gru: usize,
    /// Latent size per frame.
    pub latent_dim: usize,
    /// Hidden size of each direction of the decoder GRU.
    pub decoder_gru: usize,
    /// Widths of the first three decoder blocks.
    pub decoder_widths: [usize; 3],
    /// Width of the decoder block after the contact head.
    pub head_width: usize,
    /// Encoder (input) points per frame in training.
    pub input_points: usize,
    /// Query points per frame in training (disjoint from the input points).
    pub query_points: usize,
    /// Window length, frames.
    pub window: usize,
    /// The decoder also sees the input field at its query point, `(c, y, d)`, and where
    /// the input has a correspondence two more heads predict a correction of it
    /// (`y = y_in + Δy`, `d = d_in + Δd`; elsewhere the decoder's own y and d): a residual
    /// denoiser. It decodes only on the input's own points (no transfer). Older
    /// checkpoints: false.
    #[serde(default)]
    pub query_field: bool,
    /// One more head after the y and d heads: the logit of the probability that a query
    /// point is a contact whose predicted y and d are right (within
    /// [`crate::train::TrainConfig::confidence_tolerance_y`] and `…_d_m`): the
    /// confidence refine's fit weights each correspondence by
    /// ([`crate::InferOptions::confidence`]). Older checkpoints: false.
    #[serde(default)]
    pub confidence_head: bool,
    /// With K > 0, the decoder's own y (where the input has no correspondence) is a
    /// classification over K anchor points on the canonical hand instead of a regression:
    /// `y = Σ_k softmax(l)_k · a_k`, trained with a cross-entropy on the anchor nearest the
    /// true y. A regression under an MSE predicts the mean of the hand parts that may touch
    /// a point, which lies between them, off the hand; a classification picks one. The
    /// anchors `a_k` are weights of the model (initialised by k-means over the training
    /// set's contacts, [`crate::y_anchors_from`]). Older checkpoints: 0.
    #[serde(default)]
    pub y_anchors: usize,
    /// With r > 0, the decoder reads each query point's own history: after its third
    /// block, a per-point temporal context ([`crate::layers::PointTemporal`], two dilated
    /// temporal convolutions, ±r(r + 1) frames) over the point's features across the
    /// window. The rest of the decoder sees one frame at a time. Older checkpoints: 0.
    #[serde(default)]
    pub point_temporal_radius: usize,
    /// With k > 0 (and [`NetConfig::query_field`]), each query also carries the input
    /// field of its k nearest object points ([`crate::neighbour_field`]): the fraction of
    /// them with a correspondence, and their mean y and d, as five more inputs of the
    /// decoder's first block. Older checkpoints: 0.
    #[serde(default)]
    pub neighbours: usize,
    /// With [`NetConfig::neighbours`]: where the input has no correspondence at a point but
    /// some neighbours have one, two more heads predict a correction of the neighbours'
    /// mean y and d, instead of the decoder regenerating them from its per-frame latent.
    /// Older checkpoints: false.
    #[serde(default)]
    pub neighbour_heads: bool,
}

impl NetConfig {
    /// The configuration without its name and training-only settings (points per
    /// window): two configurations with equal architectures have the same layers, and
    /// weights can move between them. Every other field counts, new ones included.
    pub fn architecture(&self) -> NetConfig {
        NetConfig {
            name: String::new(),
            input_points: 0,
            query_points: 0,
            ..self.clone()
        }
    }

    /// The official widths (`model.py`): 1,506,693 parameters, 2000 input and 2000 query
    /// points, T = 30.
    pub fn paper() -> NetConfig {
        NetConfig {
            name: "paper".into(),
            input_dim: 11,
            encoder_widths: [32, 64, 128, 256],
            encoder_gru: 256,
            latent_dim: 64,
            decoder_gru: 128,
            decoder_widths: [128, 64, 32],
            head_width: 16,
            input_points: 2000,
            query_points: 2000,
            window: 30,
            query_field: false,
            confidence_head: false,
            y_anchors: 0,
            point_temporal_radius: 0,
            neighbours: 0,
            neighbour_heads: false,
        }
    }

    /// Half the widths, an eighth of the points: trainable on two CPU cores in about an
    /// hour.
    pub fn small() -> NetConfig {
        NetConfig {
            name: "small".into(),
            encoder_widths: [16, 32, 64, 128],
            encoder_gru: 128,
            latent_dim: 64,
            decoder_gru: 64,
            decoder_widths: [64, 32, 16],
            head_width: 16,
            input_points: 256,
            query_points: 256,
            ..NetConfig::paper()
        }
    }

    /// `small`'s widths with the residual decoder ([`NetConfig::query_field`]): it corrects
    /// the field it is given (for example the field of refine's temporal fit) instead of
    /// rebuilding it from the per-frame latent alone.
    pub fn residual() -> NetConfig {
        NetConfig {
            name: "residual".into(),
            query_field: true,
            ..NetConfig::small()
        }
    }

    /// `residual` with the confidence head ([`NetConfig::confidence_head`]): warm-started
    /// from a `residual` checkpoint, the head can be trained alone
    /// ([`crate::train::TrainConfig::train_only_confidence`]).
    pub fn residual_confidence() -> NetConfig {
        NetConfig {
            name: "residual-confidence".into(),
            confidence_head: true,
            ..NetConfig::residual()
        }
    }

    /// `residual` with its own y classified over 128 anchors on the hand
    /// ([`NetConfig::y_anchors`]); warm-starts from a `residual` checkpoint.
    pub fn residual_anchors() -> NetConfig {
        NetConfig {
            name: "residual-anchors".into(),
            y_anchors: 128,
            ..NetConfig::residual()
        }
    }

    /// `residual` with a per-point temporal context in the decoder
    /// ([`NetConfig::point_temporal_radius`] 3: ±12 frames of each point's own features);
    /// warm-starts from a `residual` checkpoint as the identity (the context's projection
    /// starts at zero).
    pub fn residual_temporal() -> NetConfig {
        NetConfig {
            name: "residual-temporal".into(),
            point_temporal_radius: 3,
            ..NetConfig::residual()
        }
    }

    /// `residual` whose queries also carry their 16 nearest points' input field
    /// ([`NetConfig::neighbours`]), and which corrects the neighbours' mean y and d where
    /// only they have a correspondence ([`NetConfig::neighbour_heads`]); warm-starts from
    /// a `residual` checkpoint.
    pub fn residual_neighbours() -> NetConfig {
        NetConfig {
            name: "residual-neighbours".into(),
            neighbours: 16,
            neighbour_heads: true,
            ..NetConfig::residual()
        }
    }

    /// `residual-neighbours` without its heads: the neighbours' field is only an input
    /// of the decoder, so a warm start from a `residual` checkpoint is that model exactly
    /// (the new inputs' weights start at zero).
    pub fn residual_neighbours_input() -> NetConfig {
        NetConfig {
            name: "residual-neighbours-input".into(),
            neighbour_heads: false,
            ..NetConfig::residual_neighbours()
        }
    }

    /// Per-point channels of a query ([`query_channel`]): position and normal (6), plus
    /// the input field's `c, y, d` (5) with [`NetConfig::query_field`], plus the
    /// neighbours' fraction with a correspondence, mean y and mean d (5) with
    /// [`NetConfig::neighbours`].
    pub fn query_dim(&self) -> usize {
        match (self.query_field, self.reads_neighbours()) {
            (false, _) => query_channel::FIELD,
            (true, false) => query_channel::NEIGHBOURS,
            (true, true) => query_channel::END,
        }
    }

    /// Whether the queries carry the neighbours' field: [`NetConfig::neighbours`] > 0 on a
    /// residual decoder ([`NetConfig::query_field`]); without one it is ignored.
    pub fn reads_neighbours(&self) -> bool {
        self.query_field && self.neighbours > 0
    }

    /// For tests: trains in seconds.
    pub fn tiny() -> NetConfig {
        NetConfig {
            name: "tiny".into(),
            encoder_widths: [16, 16, 32, 32],
            encoder_gru: 32,
            latent_dim: 16,
            decoder_gru: 16,
            decoder_widths: [16, 16, 16],
            head_width: 8,
            input_points: 64,
            query_points: 64,
            ..NetConfig::paper()
        }
    }

    /// The names [`NetConfig::by_name`] knows.
    pub const NAMES: [&'static str; 9] = [
        "paper",
        "small",
        "residual",
        "residual-confidence",
        "residual-anchors",
        "residual-temporal",
        "residual-neighbours",
        "residual-neighbours-input",
        "tiny",
    ];

    /// A named configuration (one of [`NetConfig::NAMES`]).
    pub fn by_name(name: &str) -> Option<NetConfig> {
        match name {
            "paper" => Some(NetConfig::paper()),
            "small" => Some(NetConfig::small()),
            "tiny" => Some(NetConfig::tiny()),
            "residual" => Some(NetConfig::residual()),
            "residual-confidence" => Some(NetConfig::residual_confidence()),
            "residual-anchors" => Some(NetConfig::residual_anchors()),
            "residual-temporal" => Some(NetConfig::residual_temporal()),
            "residual-neighbours" => Some(NetConfig::residual_neighbours()),
            "residual-neighbours-input" => Some(NetConfig::residual_neighbours_input()),
            _ => None,
        }
    }
}
