//! Model configurations, selectable by name and stored with every checkpoint.

use serde::{Deserialize, Serialize};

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

    /// A named configuration.
    pub fn by_name(name: &str) -> Option<NetConfig> {
        match name {
            "paper" => Some(NetConfig::paper()),
            "small" => Some(NetConfig::small()),
            "tiny" => Some(NetConfig::tiny()),
            _ => None,
        }
    }
}
