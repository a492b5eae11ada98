//! CLIP's weights: the image tower (a ViT) and the text tower (a causal transformer), read from a
//! safetensors file in OpenAI's and open_clip's state-dict naming (`visual.conv1.weight`,
//! `visual.transformer.resblocks.N.attn.in_proj_weight`, `token_embedding.weight`, ...), which
//! is what open_clip's `open_clip_model.safetensors` holds, or in Hugging Face's `CLIPModel`
//! naming (`vision_model.*`, `text_model.*`, `visual_projection`, `text_projection`,
//! `logit_scale`), mapped onto OpenAI's. No CLIP weights can be had on this machine, so the
//! shapes are inferred, checked against each other, and tested on seeded random weights of any
//! size ([`ClipWeights::random`]).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use rand::{Rng, SeedableRng};

use safetensors::SafeTensors;

use crate::error::{Error, Result};
use crate::vgg::torch_legacy::{self, Tensor as TorchTensor};
use crate::vgg::weights::{f32_safetensors, floats};

/// Head width of every CLIP transformer (OpenAI's and open_clip's configs fix it at 64).
pub const HEAD_WIDTH: usize = 64;

/// The sizes of a CLIP model, as its tensors give them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ClipConfig {
    /// Joint embedding size (ViT-B/32: 512).
    pub embed: usize,
    /// Side of the square input image in pixels (ViT-B/32: 224).
    pub image_size: usize,
    /// Side of one square patch in pixels; divides `image_size` (ViT-B/32: 32).
    pub patch: usize,
    /// Width of the image transformer's residual stream (ViT-B/32: 768), in heads of
    /// [`HEAD_WIDTH`].
    pub vision_width: usize,
    /// Residual blocks in the image tower (ViT-B/32: 12).
    pub vision_layers: usize,
    /// Text context in tokens, start and end included (CLIP: 77).
    pub context: usize,
    /// Token ids the text tower's embedding holds (CLIP: 49,408).
    pub vocab: usize,
    /// Width of the text transformer's residual stream (ViT-B/32: 512), in heads of
    /// [`HEAD_WIDTH`].
    pub text_width: usize,
    /// Residual blocks in the text tower (ViT-B/32: 12).
    pub text_layers: usize,
}

impl ClipConfig {
    /// OpenAI's ViT-B/32.
    pub const VIT_B_32: ClipConfig = ClipConfig {
        embed: 512,
        image_size: 224,
        patch: 32,
        vision_width: 768,
        vision_layers: 12,
        context: 77,
        vocab: 49408,
        text_width: 512,
        text_layers: 12,
    };

    /// Patches along each side of the image: `image_size / patch` (ViT-B/32: 7).
    pub fn grid(&self) -> usize {
        self.image_size / self.patch
    }

    /// Image tokens: the class token and one per patch.
    pub fn image_tokens(&self) -> usize {
        self.grid() * self.grid() + 1
    }
}

/// Layer norm's scale and shift.
#[derive(Clone, Debug)]
pub struct Norm {
    /// Per-feature scale γ, `[width]`.
    pub weight: Vec<f32>,
    /// Per-feature shift β, `[width]`.
    pub bias: Vec<f32>,
}

/// `y = x Wᵀ + b`, with W stored `[out, in]` as torch stores it.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `[outputs, inputs]`, row-major f32.
    pub weight: Vec<f32>,
    /// `[outputs]`.
    pub bias: Vec<f32>,
    /// Length of an input row.
    pub inputs: usize,
    /// Length of an output row.
    pub outputs: usize,
}

/// One pre-LN residual block: `x += attn(ln_1(x)); x += mlp(ln_2(x))`, the MLP 4× wide with
/// QuickGELU.
#[derive(Clone, Debug)]
pub struct Block {
    /// Layer norm before the attention half.
    pub ln_1: Norm,
    /// Q, K and V stacked: `[3·width, width]`.
    pub in_proj: Linear,
    /// Attention's output projection, `[width, width]`.
    pub out_proj: Linear,
    /// Layer norm before the MLP half.
    pub ln_2: Norm,
    /// MLP expansion, `[4·width, width]`.
    pub fc: Linear,
    /// MLP contraction back to the stream, `[width, 4·width]`.
    pub proj: Linear,
}

/// The image tower (OpenAI's `visual.*`): a ViT over `patch`² patches with a class token,
/// every tensor row-major f32 in torch's layout.
#[derive(Clone, Debug)]
pub struct Vision {
    /// The patch embedding, a stride-`patch` convolution without bias: `[width, 3, patch, patch]`.
    pub conv1: Vec<f32>,
    /// The class token's embedding, `[width]`, prepended to the patch tokens.
    pub class_embedding: Vec<f32>,
    /// `[image_tokens, width]`.
    pub positional_embedding: Vec<f32>,
    /// Layer norm over the embedded tokens before the first block.
    pub ln_pre: Norm,
    /// The residual blocks, `vision_layers` of them, in order.
    pub blocks: Vec<Block>,
    /// Layer norm over the class token's output, before `proj`.
    pub ln_post: Norm,
    /// `[width, embed]`, applied as `x · proj`.
    pub proj: Vec<f32>,
}

/// The text tower (OpenAI's top-level `token_embedding`, `transformer.*`, ...): a causal
/// transformer over `context` tokens, every tensor row-major f32 in torch's layout.
#[derive(Clone, Debug)]
pub struct Text {
    /// `[vocab, width]`.
    pub token_embedding: Vec<f32>,
    /// `[context, width]`.
    pub positional_embedding: Vec<f32>,
    /// The causal residual blocks, `text_layers` of them, in order.
    pub blocks: Vec<Block>,
    /// Layer norm at the end-of-text token's position, before `projection`.
    pub ln_final: Norm,
    /// `[width, embed]`, applied as `x · text_projection`.
    pub projection: Vec<f32>,
}

/// A whole CLIP model in memory, both towers, read by [`ClipWeights::load`] or
/// [`ClipWeights::from_bytes`], or made by [`ClipWeights::random`].
#[derive(Clone, Debug)]
pub struct ClipWeights {
    /// The sizes, inferred from the tensors' shapes and checked against each other.
    pub config: ClipConfig,
    /// Image encoder E_I.
    pub vision: Vision,
    /// Text encoder E_T.
    pub text: Text,
    /// log of the logit scale CLIP learned (it multiplies cosine similarities).
    pub logit_scale: f32,
}

/// Where a file's tensor values come from, converted to f32 only when read.
type Values<'a> = Box<dyn Fn() -> std::result::Result<Vec<f32>, String> + 'a>;

/// One tensor as the file holds it: its shape and its values.
struct Entry<'a> {
    shape: Vec<usize>,
    values: Values<'a>,
}

/// A file's tensors by their names in OpenAI's state dict, whatever the file's own layout
/// (`layout` names it in errors).
struct Tensors<'a> {
    entries: HashMap<String, Entry<'a>>,
    origin: &'a Path,
    layout: &'static str,
}

/// A safetensors tensor's values, if its dtype is a float one.
fn safetensors_values<'a>(t: safetensors::tensor::TensorView<'a>) -> Values<'a> {
    Box::new(move || floats(t.dtype(), t.data()).ok_or(format!("{:?}", t.dtype())))
}

impl<'a> Tensors<'a> {
    /// A safetensors file's tensors: in OpenAI's naming as they are, in Hugging Face's
    /// `CLIPModel` naming mapped onto it.
    fn from_safetensors(st: &'a SafeTensors<'a>, origin: &'a Path) -> Result<Self> {
        if st.tensor(HF_PATCH).is_ok() {
            return Tensors::hugging_face(st, origin);
        }
        let entries = st
            .tensors()
            .into_iter()
            .map(|(name, t)| {
                let shape = t.shape().to_vec();
                (
                    name,
                    Entry {
                        shape,
                        values: safetensors_values(t),
                    },
                )
            })
            .collect();
        Ok(Tensors {
            entries,
            origin,
            layout: "OpenAI's or open_clip's naming",
        })
    }

    /// Hugging Face's `CLIPModel` (`transformers`' `modeling_clip.py`): renamed tensors, the
    /// separate q/k/v projections stacked into `in_proj` (rows q, k, v, as torch's
    /// `MultiheadAttention` packs them), and the two projections, `nn.Linear`s without bias
    /// stored `[embed, width]`, transposed to OpenAI's `[width, embed]` matrices.
    fn hugging_face(st: &'a SafeTensors<'a>, origin: &'a Path) -> Result<Self> {
        let mut entries = HashMap::new();
        let mut qkv: HashMap<String, [Option<safetensors::tensor::TensorView<'a>>; 3]> =
            HashMap::new();
        for (name, t) in st.tensors() {
            // The index buffers `position_ids` some exports carry are no weights.
            if name.ends_with("embeddings.position_ids") {
                continue;
            }
            let unknown = || {
                Error::format(
                    origin,
                    format!(
                        "unexpected tensor `{name}` in a Hugging Face CLIPModel file (its \
                         `vision_model.`/`text_model.` towers, `visual_projection`, \
                         `text_projection` and `logit_scale` are understood)"
                    ),
                )
            };
            let Some(openai) = hugging_face_name(&name) else {
                return Err(unknown());
            };
            if let Some((prefix, which, part)) = openai.split_once("attn.").and_then(|(p, rest)| {
                let (proj, part) = rest.split_once("_proj.")?;
                let which = ["q", "k", "v"].iter().position(|q| *q == proj)?;
                Some((p.to_string(), which, part.to_string()))
            }) {
                let key = format!("{prefix}attn.in_proj_{part}");
                qkv.entry(key).or_default()[which] = Some(t);
                continue;
            }
            let shape = t.shape().to_vec();
            let entry = if openai == "visual.proj" || openai == "text_projection" {
                let &[rows, cols] = &shape[..] else {
                    return Err(Error::format(
                        origin,
                        format!("`{name}` has shape {shape:?}, not [embed, width]"),
                    ));
                };
                let values = safetensors_values(t);
                Entry {
                    shape: vec![cols, rows],
                    values: Box::new(move || {
                        let v = values()?;
                        Ok((0..rows * cols)
                            .map(|i| v[(i % rows) * cols + i / rows])
                            .collect())
                    }),
                }
            } else {
                Entry {
                    shape,
                    values: safetensors_values(t),
                }
            };
            entries.insert(openai, entry);
        }
        for (key, parts) in qkv {
            let [Some(q), Some(k), Some(v)] = parts else {
                return Err(Error::format(
                    origin,
                    format!("`{key}` needs all three of q_proj, k_proj and v_proj"),
                ));
            };
            let (qs, ks, vs) = (q.shape().to_vec(), k.shape().to_vec(), v.shape().to_vec());
            if qs != ks || qs != vs || qs.is_empty() {
                return Err(Error::format(
                    origin,
                    format!("`{key}`: q, k and v have shapes {qs:?}, {ks:?}, {vs:?}"),
                ));
            }
            let mut shape = qs;
            shape[0] *= 3;
            let parts = [q, k, v].map(safetensors_values);
            let values: Values<'a> = Box::new(move || {
                let mut all = Vec::new();
                for p in &parts {
                    all.extend(p()?);
                }
                Ok(all)
            });
            entries.insert(key, Entry { shape, values });
        }
        Ok(Tensors {
            entries,
            origin,
            layout: "Hugging Face's CLIPModel naming, mapped onto OpenAI's",
        })
    }

    /// A PyTorch file's tensors (`vgg::torch_legacy`), named by their state-dict paths.
    fn from_torch(tensors: &'a BTreeMap<String, TorchTensor>, origin: &'a Path) -> Self {
        let entries = tensors
            .iter()
            .map(|(name, t)| {
                let values: Values<'a> =
                    Box::new(move || t.to_f32().ok_or(format!("{:?}", t.dtype())));
                let shape = t.shape().to_vec();
                (name.clone(), Entry { shape, values })
            })
            .collect();
        Tensors {
            entries,
            origin,
            layout: "a PyTorch file's state-dict paths",
        }
    }

    fn has(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }

    fn entry(&self, name: &str) -> Result<&Entry<'a>> {
        self.entries.get(name).ok_or_else(|| self.missing(name))
    }

    fn shape(&self, name: &str) -> Result<Vec<usize>> {
        Ok(self.entry(name)?.shape.clone())
    }

    fn missing(&self, name: &str) -> Error {
        Error::format(
            self.origin,
            format!(
                "missing tensor `{name}`: expected a CLIP state dict (read in {}; OpenAI's names \
                 are `visual.conv1.weight`, `token_embedding.weight`, ...)",
                self.layout
            ),
        )
    }

    /// The tensor `name`, which must have `shape`.
    fn read(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let t = self.entry(name)?;
        if t.shape != shape {
            return Err(Error::format(
                self.origin,
                format!(
                    "`{name}` has shape {:?} where the rest of the model needs {shape:?}",
                    t.shape
                ),
            ));
        }
        let values = (t.values)().map_err(|dtype| {
            Error::format(
                self.origin,
                format!("`{name}` is {dtype}, not a float type"),
            )
        })?;
        if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::format(
                self.origin,
                format!("`{name}` holds a non-finite value at element {bad}"),
            ));
        }
        Ok(values)
    }

    fn norm(&self, prefix: &str, width: usize) -> Result<Norm> {
        Ok(Norm {
            weight: self.read(&format!("{prefix}.weight"), &[width])?,
            bias: self.read(&format!("{prefix}.bias"), &[width])?,
        })
    }

    fn linear(&self, weight: &str, bias: &str, inputs: usize, outputs: usize) -> Result<Linear> {
        Ok(Linear {
            weight: self.read(weight, &[outputs, inputs])?,
            bias: self.read(bias, &[outputs])?,
            inputs,
            outputs,
        })
    }

    fn blocks(&self, prefix: &str, width: usize, layers: usize) -> Result<Vec<Block>> {
        (0..layers)
            .map(|i| {
                let p = format!("{prefix}.resblocks.{i}");
                Ok(Block {
                    ln_1: self.norm(&format!("{p}.ln_1"), width)?,
                    in_proj: self.linear(
                        &format!("{p}.attn.in_proj_weight"),
                        &format!("{p}.attn.in_proj_bias"),
                        width,
                        3 * width,
                    )?,
                    out_proj: self.linear(
                        &format!("{p}.attn.out_proj.weight"),
                        &format!("{p}.attn.out_proj.bias"),
                        width,
                        width,
                    )?,
                    ln_2: self.norm(&format!("{p}.ln_2"), width)?,
                    fc: self.linear(
                        &format!("{p}.mlp.c_fc.weight"),
                        &format!("{p}.mlp.c_fc.bias"),
                        width,
                        4 * width,
                    )?,
                    proj: self.linear(
                        &format!("{p}.mlp.c_proj.weight"),
                        &format!("{p}.mlp.c_proj.bias"),
                        4 * width,
                        width,
                    )?,
                })
            })
            .collect()
    }

    /// How many `{prefix}.resblocks.N` there are.
    fn layers(&self, prefix: &str) -> usize {
        (0..)
            .take_while(|i| self.has(&format!("{prefix}.resblocks.{i}.ln_1.weight")))
            .count()
    }
}

impl ClipWeights {
    /// Reads a CLIP state dict from safetensors bytes; `origin` names the file in errors.
    pub fn from_safetensors(bytes: &[u8], origin: &Path) -> Result<ClipWeights> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| Error::format(origin, format!("not a readable safetensors file: {e}")))?;
        let t = Tensors::from_safetensors(&st, origin)?;
        ClipWeights::from_tensors(&t)
    }

    /// The model from a file's tensors in OpenAI's naming, every size inferred and checked.
    fn from_tensors(t: &Tensors<'_>) -> Result<ClipWeights> {
        let origin = t.origin;
        let bad = |msg: String| Error::format(origin, msg);
        if t.has("visual.attnpool.positional_embedding") {
            return Err(bad(
                "this is a ResNet CLIP (RN50 and the like): only ViT image towers are supported; \
                 use ViT-B-32's weights"
                    .into(),
            ));
        }
        let conv = t.shape("visual.conv1.weight")?;
        let [vision_width, 3, patch, patch2] = conv[..] else {
            return Err(bad(format!(
                "`visual.conv1.weight` has shape {conv:?}, not [width, 3, patch, patch]: only \
                 ViT image towers are supported (not the ResNet ones)"
            )));
        };
        let positions = t.shape("visual.positional_embedding")?;
        let grid =
            (positions.first().copied().unwrap_or(0).saturating_sub(1) as f64).sqrt() as usize;
        let text_pos = t.shape("positional_embedding")?;
        let tokens = t.shape("token_embedding.weight")?;
        let projection = t.shape("text_projection")?;
        let (Some(&context), Some(&vocab), Some(&text_width), Some(&embed)) = (
            text_pos.first(),
            tokens.first(),
            tokens.get(1),
            projection.get(1),
        ) else {
            return Err(bad(
                "the text tower's embeddings are not two-dimensional".into()
            ));
        };
        let config = ClipConfig {
            embed,
            image_size: grid * patch,
            patch,
            vision_width,
            vision_layers: t.layers("visual.transformer"),
            context,
            vocab,
            text_width,
            text_layers: t.layers("transformer"),
        };
        config_check(&config).map_err(bad)?;
        if patch != patch2 || grid * grid + 1 != positions[0] {
            return Err(bad(format!(
                "patches of {patch}×{patch2} and {} image positions do not make a square grid",
                positions[0]
            )));
        }
        let vw = vision_width;
        let vision = Vision {
            conv1: t.read("visual.conv1.weight", &[vw, 3, patch, patch])?,
            class_embedding: t.read("visual.class_embedding", &[vw])?,
            positional_embedding: t
                .read("visual.positional_embedding", &[config.image_tokens(), vw])?,
            ln_pre: t.norm("visual.ln_pre", vw)?,
            blocks: t.blocks("visual.transformer", vw, config.vision_layers)?,
            ln_post: t.norm("visual.ln_post", vw)?,
            proj: t.read("visual.proj", &[vw, embed])?,
        };
        let tw = text_width;
        let text = Text {
            token_embedding: t.read("token_embedding.weight", &[vocab, tw])?,
            positional_embedding: t.read("positional_embedding", &[context, tw])?,
            blocks: t.blocks("transformer", tw, config.text_layers)?,
            ln_final: t.norm("ln_final", tw)?,
            projection: t.read("text_projection", &[tw, embed])?,
        };
        let logit_scale = t.read("logit_scale", &[])?[0];
        Ok(ClipWeights {
            config,
            vision,
            text,
            logit_scale,
        })
    }

    /// Reads CLIP weights from a file in any layout it can be had in: safetensors (OpenAI's
    /// and open_clip's naming, or Hugging Face's `CLIPModel`), a PyTorch zip archive (OpenAI's
    /// TorchScript `ViT-B-32.pt`, open_clip's `.bin` state dict) or a legacy `torch.save`
    /// state dict, told apart by their first bytes.
    pub fn load(path: &Path) -> Result<ClipWeights> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        ClipWeights::from_bytes(&bytes, path)
    }

    /// [`ClipWeights::load`] of bytes already read; `origin` names the file in errors.
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<ClipWeights> {
        let torch = if bytes.starts_with(b"PK\x03\x04") {
            Some(torch_legacy::read_zip(bytes, origin)?)
        } else if bytes.starts_with(b"\x80\x02\x8a") {
            Some(torch_legacy::read_bytes(bytes, origin)?)
        } else {
            None
        };
        if let Some(tensors) = torch {
            return ClipWeights::from_tensors(&Tensors::from_torch(&tensors, origin));
        }
        ClipWeights::from_safetensors(bytes, origin).map_err(|e| match e {
            Error::Format { msg, .. } if msg.starts_with("not a readable safetensors file") => {
                Error::format(
                    origin,
                    format!(
                        "not CLIP weights in a layout this reads ({msg}): expected safetensors \
                         (OpenAI's or open_clip's naming, or Hugging Face's CLIPModel), a \
                         PyTorch zip archive (OpenAI's TorchScript ViT-B-32.pt, open_clip's \
                         .bin) or a legacy torch.save state dict"
                    ),
                )
            }
            e => e,
        })
    }

    /// Seeded random weights of `config`, scaled as CLIP's initialisation scales them, so that
    /// activations stay in range through every layer.
    pub fn random(config: ClipConfig, seed: u64) -> Result<ClipWeights> {
        config_check(&config).map_err(Error::InvalidInput)?;
        let mut g = Gen(rand_chacha::ChaCha8Rng::seed_from_u64(seed));
        let c = config;
        let (vw, tw) = (c.vision_width, c.text_width);
        let inv_sqrt = |n: usize| (n as f32).powf(-0.5);
        let vision = Vision {
            conv1: g.normal(vw * 3 * c.patch * c.patch, inv_sqrt(3 * c.patch * c.patch)),
            class_embedding: g.normal(vw, inv_sqrt(vw)),
            positional_embedding: g.normal(c.image_tokens() * vw, inv_sqrt(vw)),
            ln_pre: g.norm(vw),
            blocks: g.blocks(vw, c.vision_layers),
            ln_post: g.norm(vw),
            proj: g.normal(vw * c.embed, inv_sqrt(vw)),
        };
        let text = Text {
            token_embedding: g.normal(c.vocab * tw, 0.02),
            positional_embedding: g.normal(c.context * tw, 0.01),
            blocks: g.blocks(tw, c.text_layers),
            ln_final: g.norm(tw),
            projection: g.normal(tw * c.embed, inv_sqrt(tw)),
        };
        Ok(ClipWeights {
            config,
            vision,
            text,
            logit_scale: (1.0f32 / 0.07).ln(),
        })
    }

    /// The weights as safetensors in OpenAI's naming, f32: what [`ClipWeights::from_safetensors`]
    /// reads back, and what an independent implementation can load.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let c = &self.config;
        let mut out: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        let (vw, tw) = (c.vision_width, c.text_width);
        out.push((
            "visual.conv1.weight".into(),
            vec![vw, 3, c.patch, c.patch],
            &self.vision.conv1,
        ));
        out.push((
            "visual.class_embedding".into(),
            vec![vw],
            &self.vision.class_embedding,
        ));
        out.push((
            "visual.positional_embedding".into(),
            vec![c.image_tokens(), vw],
            &self.vision.positional_embedding,
        ));
        push_norm(&mut out, "visual.ln_pre", &self.vision.ln_pre);
        push_blocks(&mut out, "visual.transformer", &self.vision.blocks);
        push_norm(&mut out, "visual.ln_post", &self.vision.ln_post);
        out.push(("visual.proj".into(), vec![vw, c.embed], &self.vision.proj));
        out.push((
            "token_embedding.weight".into(),
            vec![c.vocab, tw],
            &self.text.token_embedding,
        ));
        out.push((
            "positional_embedding".into(),
            vec![c.context, tw],
            &self.text.positional_embedding,
        ));
        push_blocks(&mut out, "transformer", &self.text.blocks);
        push_norm(&mut out, "ln_final", &self.text.ln_final);
        out.push((
            "text_projection".into(),
            vec![tw, c.embed],
            &self.text.projection,
        ));
        let scale = [self.logit_scale];
        out.push(("logit_scale".into(), vec![], &scale));
        let meta = HashMap::from([("format".to_string(), "clip-openai".to_string())]);
        f32_safetensors(&out, meta)
    }
}

/// The tensor Hugging Face's `CLIPModel` always has: its layout's mark.
const HF_PATCH: &str = "vision_model.embeddings.patch_embedding.weight";

/// A Hugging Face `CLIPModel` tensor's name in OpenAI's state dict, the attention's q/k/v as
/// `attn.q_proj.weight` and the like (stacked by the caller); `None` for a name it has no
/// place for.
fn hugging_face_name(name: &str) -> Option<String> {
    const WHOLE: [(&str, &str); 7] = [
        (HF_PATCH, "visual.conv1.weight"),
        (
            "vision_model.embeddings.class_embedding",
            "visual.class_embedding",
        ),
        (
            "vision_model.embeddings.position_embedding.weight",
            "visual.positional_embedding",
        ),
        (
            "text_model.embeddings.token_embedding.weight",
            "token_embedding.weight",
        ),
        (
            "text_model.embeddings.position_embedding.weight",
            "positional_embedding",
        ),
        ("visual_projection.weight", "visual.proj"),
        ("text_projection.weight", "text_projection"),
    ];
    if name == "logit_scale" {
        return Some(name.into());
    }
    if let Some((_, to)) = WHOLE.iter().find(|(from, _)| *from == name) {
        return Some(to.to_string());
    }
    // `pre_layrnorm` is Hugging Face's own spelling.
    const NORMS: [(&str, &str); 3] = [
        ("vision_model.pre_layrnorm.", "visual.ln_pre."),
        ("vision_model.post_layernorm.", "visual.ln_post."),
        ("text_model.final_layer_norm.", "ln_final."),
    ];
    for (from, to) in NORMS {
        if let Some(part @ ("weight" | "bias")) = name.strip_prefix(from) {
            return Some(format!("{to}{part}"));
        }
    }
    let (tower, rest) = if let Some(rest) = name.strip_prefix("vision_model.encoder.layers.") {
        ("visual.transformer", rest)
    } else {
        (
            "transformer",
            name.strip_prefix("text_model.encoder.layers.")?,
        )
    };
    let (layer, rest) = rest.split_once('.')?;
    layer.parse::<usize>().ok()?;
    let (module, part) = rest.rsplit_once('.')?;
    if part != "weight" && part != "bias" {
        return None;
    }
    let module = match module {
        "layer_norm1" => "ln_1",
        "layer_norm2" => "ln_2",
        "mlp.fc1" => "mlp.c_fc",
        "mlp.fc2" => "mlp.c_proj",
        "self_attn.out_proj" => "attn.out_proj",
        "self_attn.q_proj" => "attn.q_proj",
        "self_attn.k_proj" => "attn.k_proj",
        "self_attn.v_proj" => "attn.v_proj",
        _ => return None,
    };
    Some(format!("{tower}.resblocks.{layer}.{module}.{part}"))
}

/// Seeded random tensors for [`ClipWeights::random`].
struct Gen(rand_chacha::ChaCha8Rng);

impl Gen {
    /// `n` normal values of deviation `std` (Box-Muller: rand's normal lives in rand_distr, a
    /// crate the project does not otherwise need).
    fn normal(&mut self, n: usize, std: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let (u, v): (f32, f32) = (self.0.gen_range(1e-7..1.0), self.0.gen());
                std * (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
            })
            .collect()
    }

    fn norm(&mut self, width: usize) -> Norm {
        Norm {
            weight: self
                .normal(width, 0.1)
                .into_iter()
                .map(|v| 1.0 + v)
                .collect(),
            bias: self.normal(width, 0.1),
        }
    }

    fn linear(&mut self, inputs: usize, outputs: usize) -> Linear {
        Linear {
            weight: self.normal(inputs * outputs, (inputs as f32).powf(-0.5)),
            bias: self.normal(outputs, 0.02),
            inputs,
            outputs,
        }
    }

    fn blocks(&mut self, width: usize, layers: usize) -> Vec<Block> {
        (0..layers)
            .map(|_| Block {
                ln_1: self.norm(width),
                in_proj: self.linear(width, 3 * width),
                out_proj: self.linear(width, width),
                ln_2: self.norm(width),
                fc: self.linear(width, 4 * width),
                proj: self.linear(4 * width, width),
            })
            .collect()
    }
}

fn push_norm<'a>(out: &mut Vec<(String, Vec<usize>, &'a [f32])>, prefix: &str, n: &'a Norm) {
    out.push((format!("{prefix}.weight"), vec![n.weight.len()], &n.weight));
    out.push((format!("{prefix}.bias"), vec![n.bias.len()], &n.bias));
}

fn push_linear<'a>(
    out: &mut Vec<(String, Vec<usize>, &'a [f32])>,
    weight: String,
    bias: String,
    l: &'a Linear,
) {
    out.push((weight, vec![l.outputs, l.inputs], &l.weight));
    out.push((bias, vec![l.outputs], &l.bias));
}

fn push_blocks<'a>(
    out: &mut Vec<(String, Vec<usize>, &'a [f32])>,
    prefix: &str,
    blocks: &'a [Block],
) {
    for (i, b) in blocks.iter().enumerate() {
        let p = format!("{prefix}.resblocks.{i}");
        push_norm(out, &format!("{p}.ln_1"), &b.ln_1);
        let a = format!("{p}.attn");
        push_linear(
            out,
            format!("{a}.in_proj_weight"),
            format!("{a}.in_proj_bias"),
            &b.in_proj,
        );
        push_linear(
            out,
            format!("{a}.out_proj.weight"),
            format!("{a}.out_proj.bias"),
            &b.out_proj,
        );
        push_norm(out, &format!("{p}.ln_2"), &b.ln_2);
        let m = format!("{p}.mlp");
        push_linear(
            out,
            format!("{m}.c_fc.weight"),
            format!("{m}.c_fc.bias"),
            &b.fc,
        );
        push_linear(
            out,
            format!("{m}.c_proj.weight"),
            format!("{m}.c_proj.bias"),
            &b.proj,
        );
    }
}

/// Sizes the towers can run with: whole heads, a patch that tiles the image, something of each.
fn config_check(c: &ClipConfig) -> std::result::Result<(), String> {
    let sizes = [
        c.embed,
        c.patch,
        c.vision_width,
        c.vision_layers,
        c.context,
        c.vocab,
        c.text_width,
        c.text_layers,
    ];
    if sizes.contains(&0) || c.image_size < c.patch {
        return Err(format!("an empty CLIP tower: {c:?}"));
    }
    if !c.vision_width.is_multiple_of(HEAD_WIDTH) || !c.text_width.is_multiple_of(HEAD_WIDTH) {
        return Err(format!(
            "tower widths {} and {} are not whole heads of {HEAD_WIDTH}",
            c.vision_width, c.text_width
        ));
    }
    if !c.image_size.is_multiple_of(c.patch) {
        return Err(format!(
            "{}-px images do not split into {}-px patches",
            c.image_size, c.patch
        ));
    }
    Ok(())
}

// The other layouts' writers, shared with the numpy cross-check (tests/clip.rs).
#[cfg(test)]
#[path = "../../tests/support/clip_layouts.rs"]
mod layouts;

#[cfg(test)]
mod tests {
    use super::layouts::{as_hugging_face, hugging_face_safetensors, read_f32, torchscript};
    use super::layouts::{Named, Storage};
    use super::*;

    const TINY: ClipConfig = ClipConfig {
        embed: 8,
        image_size: 32,
        patch: 16,
        vision_width: 64,
        vision_layers: 1,
        context: 5,
        vocab: 11,
        text_width: 64,
        text_layers: 2,
    };

    /// The tiny model's safetensors with `edit` applied to its tensor list before writing.
    fn written(edit: impl FnOnce(&mut Vec<Named>)) -> Vec<u8> {
        let mut tensors = tiny_tensors(3);
        edit(&mut tensors);
        let refs: Vec<(String, Vec<usize>, &[f32])> = tensors
            .iter()
            .map(|(n, s, v)| (n.clone(), s.clone(), v.as_slice()))
            .collect();
        f32_safetensors(&refs, HashMap::new()).unwrap()
    }

    /// The tiny model of `seed`'s tensors in OpenAI's naming.
    fn tiny_tensors(seed: u64) -> Vec<Named> {
        let w = ClipWeights::random(TINY, seed).unwrap();
        read_f32(&w.to_safetensors().unwrap())
    }

    /// The tiny model as a Hugging Face file, with `edit` applied to its tensors before writing.
    fn hugging_face(edit: impl FnOnce(&mut Vec<Named>)) -> Vec<u8> {
        let mut tensors = as_hugging_face(tiny_tensors(3));
        edit(&mut tensors);
        hugging_face_safetensors(&tensors)
    }

    fn error(bytes: &[u8]) -> String {
        ClipWeights::from_safetensors(bytes, Path::new("clip.safetensors"))
            .expect_err("refused")
            .to_string()
    }

    #[test]
    fn weights_round_trip_and_their_sizes_are_inferred() {
        let w = ClipWeights::random(TINY, 3).unwrap();
        let back =
            ClipWeights::from_safetensors(&w.to_safetensors().unwrap(), Path::new("x")).unwrap();
        assert_eq!(back.config, TINY);
        assert_eq!(
            back.vision.blocks[0].fc.weight,
            w.vision.blocks[0].fc.weight
        );
        assert_eq!(
            back.text.blocks[1].in_proj.bias,
            w.text.blocks[1].in_proj.bias
        );
        assert_eq!(back.text.projection, w.text.projection);
        assert_eq!(back.logit_scale, w.logit_scale);
        assert_eq!(ClipConfig::VIT_B_32.image_tokens(), 50);
    }

    #[test]
    fn bad_weights_are_refused_with_the_tensor_named() {
        let e = error(&written(|t| t.retain(|(n, ..)| n != "visual.ln_post.bias")));
        assert!(e.contains("missing tensor `visual.ln_post.bias`"), "{e}");
        let e = error(&written(|t| {
            let fc = t
                .iter_mut()
                .find(|(n, ..)| n == "transformer.resblocks.1.mlp.c_fc.bias")
                .unwrap();
            fc.1 = vec![255];
            fc.2.truncate(255);
        }));
        assert!(
            e.contains("transformer.resblocks.1.mlp.c_fc.bias") && e.contains("[256]"),
            "{e}"
        );
        let e = error(&written(|t| {
            t.iter_mut().find(|(n, ..)| n == "visual.proj").unwrap().2[5] = f32::NAN;
        }));
        assert!(e.contains("`visual.proj` holds a non-finite value"), "{e}");
        // A ResNet image tower keeps its positions in an attention pool.
        let e = error(&written(|t| {
            let pos = t
                .iter_mut()
                .find(|(n, ..)| n == "visual.positional_embedding")
                .unwrap();
            pos.0 = "visual.attnpool.positional_embedding".into();
        }));
        assert!(e.contains("ResNet CLIP"), "{e}");
        // Patches that do not tile a square grid.
        let e = error(&written(|t| {
            let pos = t
                .iter_mut()
                .find(|(n, ..)| n == "visual.positional_embedding")
                .unwrap();
            pos.1 = vec![4, 64];
            pos.2.truncate(4 * 64);
        }));
        assert!(e.contains("square grid"), "{e}");
        assert!(error(b"not safetensors").contains("not a readable safetensors file"));
    }

    #[test]
    fn hugging_face_layout_reads_as_openai() {
        use crate::cpu::clip::encode_image;
        let openai = ClipWeights::random(TINY, 3).unwrap();
        let hf = hugging_face(|_| {});
        let st = SafeTensors::deserialize(&hf).unwrap();
        assert!(st.tensor("visual.conv1.weight").is_err(), "really renamed");
        let back = ClipWeights::from_safetensors(&hf, Path::new("hf.safetensors")).unwrap();
        assert_eq!(back.config, TINY);
        let image: Vec<f32> = (0..3 * 32 * 32)
            .map(|i| (i % 17) as f32 / 8.0 - 1.0)
            .collect();
        assert_eq!(encode_image(&back, &image), encode_image(&openai, &image));
        // Every tensor of the text tower too (a float's Debug text round-trips it exactly).
        assert_eq!(format!("{:?}", back.text), format!("{:?}", openai.text));
        assert_eq!(back.logit_scale, openai.logit_scale);
        // A name of neither layout, and a lone q projection, are refused by name.
        let e = error(&hugging_face(|t| {
            t.push((
                "vision_model.encoder.layers.0.extra.weight".into(),
                vec![1],
                vec![0.0],
            ));
        }));
        assert!(
            e.contains("unexpected tensor `vision_model.encoder.layers.0.extra.weight`"),
            "{e}"
        );
        let e = error(&hugging_face(|t| {
            t.retain(|(n, ..)| n != "text_model.encoder.layers.1.self_attn.k_proj.bias");
        }));
        assert!(
            e.contains("transformer.resblocks.1.attn.in_proj_bias") && e.contains("k_proj"),
            "{e}"
        );
    }

    #[test]
    fn torchscript_archive_reads_as_safetensors() {
        use crate::cpu::clip::encode_image;
        let w = ClipWeights::random(TINY, 4).unwrap();
        let archive = |state_dict, edit: fn(&mut _)| {
            torchscript(tiny_tensors(4), Storage::Float, state_dict, edit)
        };
        let back =
            ClipWeights::from_bytes(&archive(false, |_| {}), Path::new("ViT-B-32.pt")).unwrap();
        assert_eq!(back.config, TINY);
        let image: Vec<f32> = (0..3 * 32 * 32)
            .map(|i| (i % 13) as f32 / 6.0 - 1.0)
            .collect();
        assert_eq!(encode_image(&back, &image), encode_image(&w, &image));
        assert_eq!(format!("{:?}", back.text), format!("{:?}", w.text));
        assert_eq!(back.logit_scale, w.logit_scale);
        let refused = |bytes: &[u8]| {
            ClipWeights::from_bytes(bytes, Path::new("model.pt"))
                .expect_err("refused")
                .to_string()
        };
        // A pickle that calls anything but the tensor rebuilders is refused, naming it.
        let bin = archive(true, |_| {});
        let from_bin =
            ClipWeights::from_bytes(&bin, Path::new("open_clip_pytorch_model.bin")).unwrap();
        assert_eq!(encode_image(&from_bin, &image), encode_image(&w, &image));
        let e = refused(&archive(false, |p| {
            p.global("builtins", "eval");
            p.out.push(b'0');
        }));
        // OpenAI ships its archive in half precision: read as the halves' values.
        let halves = torchscript(tiny_tensors(4), Storage::Half, false, |_| {});
        let from_half = ClipWeights::from_bytes(&halves, Path::new("ViT-B-32.pt")).unwrap();
        let rounded: Vec<f32> = w
            .text
            .projection
            .iter()
            .map(|&v| half::f16::from_f32(v).to_f32())
            .collect();
        assert_eq!(from_half.text.projection, rounded);
        assert!(e.contains("unsupported global `builtins.eval`"), "{e}");
        let e = refused(b"GGUF\x03\x00\x00\x00 something else");
        assert!(
            e.contains("model.pt") && e.contains("TorchScript ViT-B-32.pt"),
            "{e}"
        );
        let e = refused(&[b"PK\x03\x04".as_slice(), &[0; 40]].concat());
        assert!(e.contains("torch zip archive"), "{e}");
    }

    #[test]
    fn sizes_that_cannot_run_are_refused() {
        let odd = ClipConfig {
            vision_width: 96,
            ..TINY
        };
        let e = ClipWeights::random(odd, 1).err().unwrap().to_string();
        assert!(e.contains("whole heads"), "{e}");
        let ragged = ClipConfig {
            image_size: 40,
            ..TINY
        };
        let e = ClipWeights::random(ragged, 1).err().unwrap().to_string();
        assert!(e.contains("do not split"), "{e}");
    }
}
