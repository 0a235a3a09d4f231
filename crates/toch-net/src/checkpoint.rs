//! Checkpoints: safetensors weights plus a JSON description (model configuration, the
//! canonical space and hand model the fields were computed with, the training data, and
//! metrics). Both files are written atomically (temporary file + rename).

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::config::NetConfig;
use crate::error::{NetError, Result};
use crate::model::TemporalPointAE;

/// Version of the checkpoint layout.
pub const CHECKPOINT_FORMAT: &str = "toch-net-checkpoint-1";

/// The JSON half of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// [`CHECKPOINT_FORMAT`].
    pub format: String,
    /// The model.
    pub config: NetConfig,
    /// Hand model names the training fields came from (right, left).
    pub hand_models: Vec<String>,
    /// Canonical space scale (1/m) of `y`.
    pub canonical_scale: f64,
    /// Canonical space centre (m).
    pub canonical_centre: [f64; 3],
    /// Training data and run description (free-form, from the trainer).
    pub training: serde_json::Value,
    /// Metrics (validation losses, …).
    pub metrics: serde_json::Value,
    /// Which hand the training fields were computed from: `input` (the perturbed hand,
    /// as TOCH) or `temporal-fit` (refine's fitter run on it with no correspondences).
    /// Refine computes its fields the same way unless told otherwise. Older
    /// checkpoints: `input`.
    #[serde(default = "input_hand_default")]
    pub input_hand: String,
}

fn input_hand_default() -> String {
    "input".into()
}

/// A model with its variables and description.
pub struct Checkpoint {
    /// The model.
    pub model: TemporalPointAE,
    /// Its variables (for training and saving).
    pub vars: VarMap,
    /// The description.
    pub meta: CheckpointMeta,
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("meta", &self.meta)
            .finish_non_exhaustive()
    }
}

/// The two files of a checkpoint named by either of them or by their common stem.
pub fn checkpoint_paths(path: &Path) -> (PathBuf, PathBuf) {
    let stem = match path.extension().and_then(|e| e.to_str()) {
        Some("json") | Some("safetensors") => path.with_extension(""),
        _ => path.to_path_buf(),
    };
    let s = stem.display().to_string();
    (
        PathBuf::from(format!("{s}.safetensors")),
        PathBuf::from(format!("{s}.json")),
    )
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> NetError + '_ {
    move |e| NetError::Io {
        path: path.display().to_string(),
        source: e,
    }
}

/// The error for checkpoint file `name` (a path or a caller's label) with a message.
pub(crate) fn checkpoint_error(name: &str) -> impl Fn(String) -> NetError + '_ {
    move |message| NetError::Checkpoint {
        path: name.to_string(),
        message,
    }
}

impl CheckpointMeta {
    /// Whether a canonical space (scale, centre) is this checkpoint's, to float rounding.
    pub fn has_canonical_space(&self, scale: f64, centre: [f64; 3]) -> bool {
        (scale - self.canonical_scale).abs() <= 1e-6 * self.canonical_scale.abs()
            && centre
                .iter()
                .zip(&self.canonical_centre)
                .all(|(a, b)| (a - b).abs() < 1e-9)
    }
}

/// Whether the variable `name` belongs to a residual model's correction heads (the y and
/// d corrections of [`NetConfig::query_field`] and of [`NetConfig::neighbour_heads`]), which
/// start at zero both in a fresh model and in one warm-started from a model without them.
fn is_correction_head(name: &str) -> bool {
    is_residual_head(name) || is_neighbour_head(name)
}

/// The corrections of the input's y and d ([`NetConfig::query_field`]).
fn is_residual_head(name: &str) -> bool {
    name.starts_with("dec_corr_res.") || name.starts_with("dec_dist_res.")
}

/// The corrections of the neighbours' mean y and d ([`NetConfig::neighbour_heads`]).
fn is_neighbour_head(name: &str) -> bool {
    name.starts_with("dec_corr_nb.") || name.starts_with("dec_dist_nb.")
}

impl Checkpoint {
    /// A freshly initialised model, deterministic in `seed` (PyTorch's default init:
    /// U(±1/√fan_in) for linear layers, U(±1/√H) for GRUs, from one ChaCha8 stream over
    /// the variables in name order), except a residual model's correction heads (of the
    /// input's y and d, [`NetConfig::query_field`], and of the neighbours' mean,
    /// [`NetConfig::neighbour_heads`]), which start at zero.
    pub fn init(
        config: &NetConfig,
        meta: CheckpointMeta,
        seed: u64,
        device: &Device,
    ) -> Result<Checkpoint> {
        use rand::{Rng, SeedableRng};
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, device);
        let model = TemporalPointAE::new(config, vb)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let data = vars
            .data()
            .lock()
            .map_err(|_| NetError::Invalid("variable map poisoned".into()))?;
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let fan_in = |name: &str| -> usize {
            let w = name
                .rsplit_once('.')
                .map_or(name.to_string(), |(p, _)| format!("{p}.weight"));
            data.get(&w)
                .map_or(1, |v| v.dims().get(1).copied().unwrap_or(1))
        };
        for name in names {
            let var = &data[name];
            let dims = var.dims().to_vec();
            let bound = if name.contains("weight_ih")
                || name.contains("weight_hh")
                || name.contains("bias_ih")
                || name.contains("bias_hh")
            {
                1.0 / ((dims[0] / 3).max(1) as f32).sqrt()
            } else {
                1.0 / (fan_in(name).max(1) as f32).sqrt()
            };
            let n: usize = dims.iter().product();
            let values: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..=bound)).collect();
            // A residual model's correction heads start at zero (after their draws, so
            // the other layers' values do not depend on it): wherever the input has a
            // correspondence, training starts from the identity on its y and d.
            let values = if is_correction_head(name) {
                vec![0.0; n]
            } else {
                values
            };
            var.set(&candle_core::Tensor::from_vec(values, dims, device)?)?;
        }
        drop(data);
        Ok(Checkpoint { model, vars, meta })
    }

    /// The model over detached copies of the weights (the same storage, no copy), for
    /// inference: nothing it computes records an autograd graph, so no layer keeps the
    /// intermediates a backward pass would need. Built in microseconds; weights changed
    /// later by training are seen by it, as they share storage.
    pub fn inference_model(&self) -> Result<TemporalPointAE> {
        let tensors: std::collections::HashMap<String, candle_core::Tensor> = self
            .named_vars()?
            .into_iter()
            .map(|(name, var)| (name, var.as_tensor().detach()))
            .collect();
        let device = self.model_device()?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &device);
        Ok(TemporalPointAE::new(&self.meta.config, vb)?)
    }

    fn model_device(&self) -> Result<Device> {
        Ok(self
            .named_vars()?
            .first()
            .map_or(Device::Cpu, |(_, v)| v.device().clone()))
    }

    /// The trainable variables with their names, sorted by name.
    pub fn named_vars(&self) -> Result<Vec<(String, candle_core::Var)>> {
        let data = self
            .vars
            .data()
            .lock()
            .map_err(|_| NetError::Invalid("variable map poisoned".into()))?;
        let mut named: Vec<(String, candle_core::Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(named)
    }

    /// Copies `src`'s weights into this model (a warm start for fine-tuning): both must
    /// have the same layer widths (the points per training window may differ) and the
    /// same canonical hand space, else a clear error and nothing is changed.
    ///
    /// One exception: a residual model ([`NetConfig::query_field`]) starts from a plain
    /// one of the same widths. Its first decoder layer's extra input columns (the field
    /// at the query point) start at zero, and so do its correction heads, so the
    /// warm-started model outputs the plain model's field with the input's own y and d
    /// wherever the input has a correspondence.
    ///
    /// Likewise a model with the confidence head ([`NetConfig::confidence_head`]) starts
    /// from one without: every other layer is copied, and the head starts at zero (a
    /// confidence of 0.5 everywhere). So does a model with y anchors
    /// ([`NetConfig::y_anchors`]): its anchor head and anchors start at zero, and the
    /// anchors must then be set ([`Checkpoint::set_y_anchors`]). And so does a model with
    /// a per-point temporal context ([`NetConfig::point_temporal_radius`]): its
    /// convolutions keep their random start and its projection starts at zero, so the
    /// warm-started model outputs the source's field and the context can still learn.
    pub fn copy_weights_from(&mut self, src: &Checkpoint) -> Result<()> {
        let (a, b) = (&self.meta.config, &src.meta.config);
        let to_residual = a.query_field && !b.query_field;
        let to_confident = a.confidence_head && !b.confidence_head;
        let to_anchored = a.y_anchors > 0 && b.y_anchors == 0;
        let to_temporal = a.point_temporal_radius > 0 && b.point_temporal_radius == 0;
        let to_neighbours = a.neighbours > 0 && b.neighbours == 0;
        let reachable = NetConfig {
            query_field: b.query_field || to_residual,
            confidence_head: b.confidence_head || to_confident,
            y_anchors: if to_anchored {
                a.y_anchors
            } else {
                b.y_anchors
            },
            point_temporal_radius: if to_temporal {
                a.point_temporal_radius
            } else {
                b.point_temporal_radius
            },
            neighbours: if to_neighbours {
                a.neighbours
            } else {
                b.neighbours
            },
            neighbour_heads: if to_neighbours {
                a.neighbour_heads
            } else {
                b.neighbour_heads
            },
            ..b.architecture()
        } == a.architecture();
        if !reachable {
            return Err(NetError::Invalid(format!(
                "the checkpoint is the `{}` configuration, this model is `{}`: their layers differ",
                b.name, a.name
            )));
        }
        let (m, n) = (&self.meta, &src.meta);
        if !m.has_canonical_space(n.canonical_scale, n.canonical_centre) {
            return Err(NetError::Invalid(format!(
                "the checkpoint's canonical hand space (trained on {}) is not this model's ({})",
                n.hand_models.join(", "),
                m.hand_models.join(", ")
            )));
        }
        let from: std::collections::HashMap<String, candle_core::Var> =
            src.named_vars()?.into_iter().collect();
        let to = self.named_vars()?;
        // The first decoder layer of a residual model reads more channels, and one with
        // neighbours more still: the source's weights fill its first columns. Its
        // correction heads are its own.
        let widened = |k: &str| (to_residual || to_neighbours) && k == "dec0.w0.weight";
        let own = |k: &str| {
            (to_residual && is_residual_head(k))
                || (to_neighbours && is_neighbour_head(k))
                || (to_confident && k.starts_with("dec_conf."))
                || (to_anchored && (k.starts_with("dec_anchor.") || k == "y_anchors"))
                || (to_temporal && k.starts_with("dec_tconv."))
        };
        // Of its own layers, those that keep their random start: a zero convolution
        // behind a zero projection would get no gradient.
        let keeps_start = |k: &str| to_temporal && k.starts_with("dec_tconv.t");
        if to.iter().filter(|(k, _)| !own(k)).count() != from.len() {
            return Err(NetError::Invalid(format!(
                "the checkpoint has {} tensors, this model {}",
                from.len(),
                to.len()
            )));
        }
        for (ka, va) in to.iter().filter(|(k, _)| !own(k)) {
            let Some(vb) = from.get(ka) else {
                return Err(NetError::Invalid(format!("the checkpoint has no `{ka}`")));
            };
            let fits = if widened(ka) {
                va.dims()[0] == vb.dims()[0] && va.dims()[1] >= vb.dims()[1]
            } else {
                va.dims() == vb.dims()
            };
            if !fits {
                return Err(NetError::Invalid(format!(
                    "the checkpoint's `{ka}` {:?} does not match this model's {:?}",
                    vb.dims(),
                    va.dims()
                )));
            }
        }
        for (ka, va) in to.iter().filter(|(k, _)| !keeps_start(k)) {
            let v = if own(ka) {
                va.as_tensor().zeros_like()?
            } else {
                let v = from[ka].as_tensor().to_device(va.device())?;
                if widened(ka) {
                    let extra = va.dims()[1] - v.dims()[1];
                    let zeros = Tensor::zeros((v.dims()[0], extra), v.dtype(), v.device())?;
                    Tensor::cat(&[&v, &zeros], 1)?
                } else {
                    v
                }
            };
            va.set(&v)?;
        }
        Ok(())
    }

    /// The element-wise mean of several checkpoints' weights: a "model soup" (Wortsman
    /// et al., ICML 2022). Runs fine-tuned from one warm start with different seeds stay
    /// in one basin of the loss, so the mean of their weights is itself a model, often
    /// better than each of them and no slower to run. Runs from different random starts
    /// are not in one basin, and their mean is not a model; nothing here can tell.
    ///
    /// All must have the same layers ([`NetConfig::architecture`]), canonical hand space
    /// and input hand ([`CheckpointMeta::input_hand`]), else a clear error naming the
    /// first that differs. The mean is summed in f64 in the order given, so the result
    /// does not depend on anything else. The description is the first's, with
    /// `training` set to the caller's account of the sources and no metrics.
    pub fn average(sources: &[&Checkpoint], training: serde_json::Value) -> Result<Checkpoint> {
        let Some(first) = sources.first() else {
            return Err(NetError::Invalid(
                "averaging needs at least one checkpoint".into(),
            ));
        };
        let base = &first.meta;
        for (i, s) in sources.iter().enumerate().skip(1) {
            let m = &s.meta;
            let differs = if m.config.architecture() != base.config.architecture() {
                Some(format!(
                    "it is the `{}` configuration, the first is `{}`: their layers differ",
                    m.config.name, base.config.name
                ))
            } else if !base.has_canonical_space(m.canonical_scale, m.canonical_centre) {
                Some(format!(
                    "its canonical hand space (trained on {}) is not the first's ({})",
                    m.hand_models.join(", "),
                    base.hand_models.join(", ")
                ))
            } else if m.input_hand != base.input_hand {
                Some(format!(
                    "it was trained on the fields of the `{}` hand, the first on those of the `{}` hand",
                    m.input_hand, base.input_hand
                ))
            } else {
                None
            };
            if let Some(why) = differs {
                return Err(NetError::Invalid(format!(
                    "checkpoint {} of {} cannot be averaged with the first: {why}",
                    i + 1,
                    sources.len()
                )));
            }
        }
        let meta = CheckpointMeta {
            training,
            metrics: serde_json::Value::Null,
            ..base.clone()
        };
        let device = first.model_device()?;
        let ck = Checkpoint::init(&meta.config.clone(), meta, 0, &device)?;
        let maps = sources
            .iter()
            .map(|s| {
                s.named_vars()
                    .map(|v| v.into_iter().collect::<std::collections::HashMap<_, _>>())
            })
            .collect::<Result<Vec<_>>>()?;
        let n = sources.len() as f64;
        for (name, var) in ck.named_vars()? {
            let of = |map: &std::collections::HashMap<String, candle_core::Var>| {
                map[&name]
                    .as_tensor()
                    .to_device(&device)?
                    .to_dtype(DType::F64)
            };
            let mut sum = of(&maps[0])?;
            for map in &maps[1..] {
                sum = (sum + of(map)?)?;
            }
            var.set(&(sum / n)?.to_dtype(DType::F32)?)?;
        }
        ck.flush_subnormal_weights()?;
        Ok(ck)
    }

    /// Sets the anchors of [`NetConfig::y_anchors`] (`K` canonical points, for example
    /// from [`crate::y_anchors_from`]); an error if the model has none or `K` differs.
    pub fn set_y_anchors(&mut self, anchors: &[[f32; 3]]) -> Result<()> {
        let k = self.meta.config.y_anchors;
        if k == 0 || anchors.len() != k {
            return Err(NetError::Invalid(format!(
                "the `{}` configuration has {k} y anchors, {} were given",
                self.meta.config.name,
                anchors.len()
            )));
        }
        let data = self
            .vars
            .data()
            .lock()
            .map_err(|_| NetError::Invalid("variable map poisoned".into()))?;
        let var = data
            .get("y_anchors")
            .ok_or_else(|| NetError::Invalid("the model has no `y_anchors`".into()))?;
        let flat: Vec<f32> = anchors.iter().flatten().copied().collect();
        var.set(&Tensor::from_vec(flat, (k, 3), var.device())?)?;
        Ok(())
    }

    /// Number of trainable parameters.
    pub fn num_parameters(&self) -> usize {
        self.vars.all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// Writes `<stem>.safetensors` and `<stem>.json` atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let (weights, json) = checkpoint_paths(path);
        if let Some(dir) = weights.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io(dir))?;
        }
        toch_formats::replace_file(&weights, |tmp| {
            self.vars
                .save(tmp)
                .map_err(|e| std::io::Error::other(e.to_string()))
        })
        .map_err(|e| checkpoint_error(&weights.display().to_string())(e.to_string()))?;
        let text = serde_json::to_string_pretty(&self.meta)
            .map_err(|e| NetError::Invalid(e.to_string()))?;
        toch_formats::write_atomic(&json, text.as_bytes())
            .map_err(|e| checkpoint_error(&json.display().to_string())(e.to_string()))
    }

    /// Sets every subnormal weight to zero (see [`flush_subnormal`]).
    fn flush_subnormal_weights(&self) -> Result<()> {
        for v in self.vars.all_vars() {
            v.set(&flush_subnormal(v.as_tensor())?)?;
        }
        Ok(())
    }

    /// A checkpoint from its two files' contents (`name` is used in errors).
    pub fn from_bytes(
        json: &str,
        weights: &[u8],
        name: &str,
        device: &Device,
    ) -> Result<Checkpoint> {
        let meta = Self::parse_meta(json, name)?;
        Self::from_meta(meta, weights, name, device)
    }

    /// Loads a checkpoint (either file or the stem) onto `device`. Fails with the file
    /// named when it is missing, of another format, or its weights do not fit its
    /// configuration.
    pub fn load(path: &Path, device: &Device) -> Result<Checkpoint> {
        let (weights, json) = checkpoint_paths(path);
        let read_error = |p: &Path, e: std::io::Error| {
            checkpoint_error(&p.display().to_string())(
                if e.kind() == std::io::ErrorKind::NotFound {
                    "no such file: a checkpoint is a pair STEM.json + STEM.safetensors, \
                     named by either file or by STEM (the shipped ones are in \
                     fixtures/checkpoints/; `toch-cli train` writes best.* and last.*)"
                        .into()
                } else {
                    e.to_string()
                },
            )
        };
        let text = std::fs::read_to_string(&json).map_err(|e| read_error(&json, e))?;
        // The description is checked before the weights are read: a checkpoint of another
        // format fails on its JSON, whatever its weights file holds.
        let meta = Self::parse_meta(&text, &json.display().to_string())?;
        let bytes = std::fs::read(&weights).map_err(|e| read_error(&weights, e))?;
        Self::from_meta(meta, &bytes, &weights.display().to_string(), device)
    }

    /// Parses a checkpoint description and checks its format version.
    fn parse_meta(json: &str, name: &str) -> Result<CheckpointMeta> {
        let bad = checkpoint_error(name);
        let meta: CheckpointMeta = serde_json::from_str(json)
            .map_err(|e| bad(format!("not a checkpoint description: {e}")))?;
        if meta.format != CHECKPOINT_FORMAT {
            return Err(bad(format!(
                "format `{}`, this build reads `{CHECKPOINT_FORMAT}`",
                meta.format
            )));
        }
        Ok(meta)
    }

    /// Builds the model `meta` describes and sets its weights from a safetensors buffer,
    /// which must hold exactly the configuration's tensors with their shapes. The one
    /// weight loader behind [`Checkpoint::load`] and [`Checkpoint::from_bytes`].
    fn from_meta(
        meta: CheckpointMeta,
        weights: &[u8],
        name: &str,
        device: &Device,
    ) -> Result<Checkpoint> {
        let ck = Checkpoint::init(&meta.config.clone(), meta, 0, device)?;
        let bad = checkpoint_error(name);
        let misfit = |m: String| {
            bad(format!(
                "weights do not fit the `{}` configuration: {m}",
                ck.meta.config.name
            ))
        };
        let stored = candle_core::safetensors::load_buffer(weights, device)
            .map_err(|e| bad(e.to_string()))?;
        {
            let data = ck
                .vars
                .data()
                .lock()
                .map_err(|_| NetError::Invalid("variable map poisoned".into()))?;
            // A file with more tensors than the configuration is another model.
            if stored.len() != data.len() {
                return Err(misfit(format!(
                    "{} tensors, the configuration has {}",
                    stored.len(),
                    data.len()
                )));
            }
            for (k, v) in data.iter() {
                let t = stored
                    .get(k)
                    .ok_or_else(|| misfit(format!("no tensor `{k}`")))?;
                v.set(t).map_err(|e| misfit(format!("`{k}`: {e}")))?;
            }
        }
        ck.flush_subnormal_weights()?;
        Ok(ck)
    }
}

/// `t` with its subnormal entries (|x| < `f32::MIN_POSITIVE`, not 0) set to zero.
///
/// Why: Adam with L2 weight decay shrinks the weights of units that no longer receive a
/// gradient geometrically (each step by about lr·decay/ε of their value), so a long run
/// leaves some of them subnormal, and x86 arithmetic on subnormal operands is many
/// times slower. A checkpoint with 3 % of its weights subnormal (`small-continued`, as
/// saved) denoised a sequence 2.2× slower than the same weights with those set to zero,
/// and trained 2.1× slower (2.6 against 5.4 windows/s, same losses): the unexplained
/// slowdown of the later epochs of that run. Zero is where those weights are going.
pub(crate) fn flush_subnormal(t: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
    let keep = t.abs()?.ge(f32::MIN_POSITIVE)?;
    keep.where_cond(t, &t.zeros_like()?)
}
