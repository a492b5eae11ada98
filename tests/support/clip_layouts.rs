//! OpenAI-named CLIP tensors written out in the other layouts CLIP weights come in, as their own
//! writers lay them out and independently of `clip::weights`' mapping: Hugging Face's
//! `CLIPModel` safetensors, OpenAI's TorchScript archive and `torch.save`'s zip of a state dict.
//! The loader's unit tests (src/clip/weights.rs) and the numpy cross-check (tests/clip.rs)
//! include this one file by path, so both read the same files.

use std::collections::BTreeMap;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

/// One tensor: its name, shape and values.
pub type Named = (String, Vec<usize>, Vec<f32>);

/// The tensors of an f32 safetensors file (what `ClipWeights::to_safetensors` writes), by name.
pub fn read_f32(bytes: &[u8]) -> Vec<Named> {
    let st = SafeTensors::deserialize(bytes).expect("a safetensors file");
    let mut tensors: Vec<Named> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| {
            assert_eq!(t.dtype(), Dtype::F32, "{n}");
            let v = t
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            (n, t.shape().to_vec(), v)
        })
        .collect();
    // By name, so that the archives' storages are numbered alike on every run.
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    tensors
}

/// OpenAI's tensors as Hugging Face's `CLIPModel` names them, written out independently of
/// the loader's mapping: renamed, in_proj split into q/k/v, the projections transposed.
pub fn as_hugging_face(tensors: Vec<Named>) -> Vec<Named> {
    let mut out = Vec::new();
    for (name, shape, v) in tensors {
        let (tower, rest) = match name.strip_prefix("visual.") {
            Some(rest) => ("vision_model", rest.to_string()),
            None => ("text_model", name.clone()),
        };
        if let Some(rest) = rest.strip_prefix("transformer.resblocks.") {
            let (layer, module) = rest.split_once('.').unwrap();
            let p = format!("{tower}.encoder.layers.{layer}");
            if let Some(part) = module.strip_prefix("attn.in_proj_") {
                let third = v.len() / 3;
                let mut s = shape.clone();
                s[0] /= 3;
                for (i, q) in ["q", "k", "v"].iter().enumerate() {
                    let name = format!("{p}.self_attn.{q}_proj.{part}");
                    out.push((name, s.clone(), v[i * third..(i + 1) * third].to_vec()));
                }
                continue;
            }
            let module = module
                .replace("ln_1", "layer_norm1")
                .replace("ln_2", "layer_norm2")
                .replace("mlp.c_fc", "mlp.fc1")
                .replace("mlp.c_proj", "mlp.fc2")
                .replace("attn.out_proj", "self_attn.out_proj");
            out.push((format!("{p}.{module}"), shape, v));
            continue;
        }
        let transposed = |v: &[f32], rows: usize, cols: usize| -> Vec<f32> {
            (0..rows * cols)
                .map(|i| v[(i % rows) * cols + i / rows])
                .collect()
        };
        let hf = match name.as_str() {
            "visual.proj" | "text_projection" => {
                let n = if tower == "vision_model" {
                    "visual_projection"
                } else {
                    "text_projection"
                };
                let t = transposed(&v, shape[0], shape[1]);
                out.push((format!("{n}.weight"), vec![shape[1], shape[0]], t));
                continue;
            }
            "visual.conv1.weight" => "vision_model.embeddings.patch_embedding.weight".into(),
            "visual.class_embedding" => "vision_model.embeddings.class_embedding".into(),
            "visual.positional_embedding" => {
                "vision_model.embeddings.position_embedding.weight".into()
            }
            "token_embedding.weight" => "text_model.embeddings.token_embedding.weight".into(),
            "positional_embedding" => "text_model.embeddings.position_embedding.weight".into(),
            "logit_scale" => "logit_scale".into(),
            n => n
                .replace("visual.ln_pre", "vision_model.pre_layrnorm")
                .replace("visual.ln_post", "vision_model.post_layernorm")
                .replace("ln_final", "text_model.final_layer_norm"),
        };
        out.push((hf, shape, v));
    }
    out
}

/// Hugging Face tensors as `CLIPModel.save_pretrained` writes them: f32, with the int64
/// `position_ids` buffers (`[1, positions]`: 0, 1, 2, ...) that exports before transformers
/// 4.31 carry, sized by each tower's position embedding.
pub fn hugging_face_safetensors(tensors: &[Named]) -> Vec<u8> {
    let mut ids = Vec::new();
    for tower in ["vision_model", "text_model"] {
        let table = format!("{tower}.embeddings.position_embedding.weight");
        if let Some((_, shape, _)) = tensors.iter().find(|(n, ..)| *n == table) {
            let raw: Vec<u8> = (0..shape[0] as i64).flat_map(|i| i.to_le_bytes()).collect();
            ids.push((format!("{tower}.embeddings.position_ids"), shape[0], raw));
        }
    }
    let floats: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, v)| {
            (
                n.clone(),
                s.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        })
        .collect();
    let views = floats
        .iter()
        .map(|(n, s, raw)| {
            (
                n.clone(),
                TensorView::new(Dtype::F32, s.clone(), raw).unwrap(),
            )
        })
        .chain(ids.iter().map(|(n, len, raw)| {
            (
                n.clone(),
                TensorView::new(Dtype::I64, vec![1, *len], raw).unwrap(),
            )
        }));
    safetensors::serialize(views, &None).unwrap()
}

/// The element type of an archive's storages.
#[derive(Clone, Copy)]
pub enum Storage {
    /// f32, as open_clip and `torch.save` of a float model write.
    Float,
    /// f16, as OpenAI ships its TorchScript `ViT-B-32.pt`.
    Half,
}

impl Storage {
    fn class(self) -> &'static str {
        match self {
            Storage::Float => "FloatStorage",
            Storage::Half => "HalfStorage",
        }
    }
}

/// A protocol-2 pickle assembled opcode by opcode as torch's C++ `Pickler` writes a
/// TorchScript module (`torch/csrc/jit/serialization/pickler.cpp`).
#[derive(Default)]
pub struct Pickle {
    pub out: Vec<u8>,
    memo: u32,
}

impl Pickle {
    fn str(&mut self, s: &str) {
        self.out.push(b'X');
        self.out.extend((s.len() as u32).to_le_bytes());
        self.out.extend(s.as_bytes());
        // LONG_BINPUT, as the pickler memoises its strings.
        self.out.push(b'r');
        self.out.extend(self.memo.to_le_bytes());
        self.memo += 1;
    }
    fn int(&mut self, i: usize) {
        self.out.push(b'J');
        self.out.extend((i as i32).to_le_bytes());
    }
    pub fn global(&mut self, module: &str, name: &str) {
        self.out.push(b'c');
        self.out.extend(format!("{module}\n{name}\n").bytes());
    }
    fn ints(&mut self, xs: &[usize]) {
        self.out.push(b'(');
        xs.iter().for_each(|&x| self.int(x));
        self.out.push(b't');
    }
    /// `_rebuild_tensor_v2` of a view of storage `key`, of torch's class `storage`.
    fn tensor(
        &mut self,
        storage: &str,
        key: &str,
        numel: usize,
        offset: usize,
        shape: &[usize],
        stride: &[usize],
    ) {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.out.push(b'(');
        self.out.push(b'(');
        self.str("storage");
        self.global("torch", storage);
        self.str(key);
        self.str("cpu");
        self.int(numel);
        self.out.extend(b"tQ");
        self.int(offset);
        self.ints(shape);
        self.ints(stride);
        self.out.push(0x89);
        self.global("collections", "OrderedDict");
        self.out.extend(b")R");
        self.out.extend(b"tR");
    }
}

/// A module tree of named tensors, as the flat names spell it.
enum Node {
    Tensor(usize),
    Module(BTreeMap<String, Node>),
}

/// OpenAI's CLIP as a TorchScript archive (`torch.jit.save`'s zip: `data.pkl`, `data/N`,
/// `version`, `byteorder`, `constants.pkl`): one storage per tensor except that the text
/// projection is stored transposed (a strided view), each module carrying the non-tensor
/// attributes TorchScript keeps (`training`, a float, None), the text blocks their mask.
/// With `state_dict`, the pickle is `torch.save`'s of the state dict instead (open_clip's
/// `.bin`). Tensors are stored as `storage` has them; `edit` appends to the pickle before its
/// STOP.
pub fn torchscript(
    mut tensors: Vec<Named>,
    storage: Storage,
    state_dict: bool,
    edit: impl FnOnce(&mut Pickle),
) -> Vec<u8> {
    let c = tensors
        .iter()
        .find(|(n, ..)| n == "positional_embedding")
        .map(|(_, s, _)| s[0])
        .expect("a text tower");
    let layers = tensors
        .iter()
        .filter(|(n, ..)| n.starts_with("transformer.") && n.ends_with(".ln_1.weight"))
        .count();
    // OpenAI's causal mask buffer, -inf above the diagonal, which readers do without.
    let mask: Vec<f32> = (0..c * c)
        .map(|i| {
            if i % c > i / c {
                f32::NEG_INFINITY
            } else {
                0.0
            }
        })
        .collect();
    for l in 0..layers {
        tensors.push((
            format!("transformer.resblocks.{l}.attn_mask"),
            vec![c, c],
            mask.clone(),
        ));
    }
    let mut root = BTreeMap::new();
    for (i, (name, ..)) in tensors.iter().enumerate() {
        let mut node = &mut root;
        let parts: Vec<&str> = name.split('.').collect();
        for part in &parts[..parts.len() - 1] {
            let child = node
                .entry(part.to_string())
                .or_insert_with(|| Node::Module(BTreeMap::new()));
            let Node::Module(m) = child else {
                unreachable!()
            };
            node = m;
        }
        node.insert(parts[parts.len() - 1].to_string(), Node::Tensor(i));
    }
    let mut p = Pickle::default();
    p.out.extend([0x80, 2]);
    fn module(
        p: &mut Pickle,
        storage: Storage,
        name: &str,
        children: &BTreeMap<String, Node>,
        t: &[Named],
    ) {
        p.global("__torch__.clip.model", name);
        p.out.extend([b')', 0x81, b'}', b'(']);
        p.str("training");
        p.out.push(0x89);
        p.str("dropout");
        p.out.push(b'G');
        p.out.extend(0.0f64.to_be_bytes());
        p.str("bias_k");
        p.out.push(b'N');
        for (k, child) in children {
            p.str(k);
            match child {
                Node::Module(m) => module(p, storage, k, m, t),
                &Node::Tensor(i) => leaf(p, storage, i, t),
            }
        }
        p.out.extend(b"ub");
    }
    /// Tensor `i`, in storage `i`.
    fn leaf(p: &mut Pickle, storage: Storage, i: usize, t: &[Named]) {
        let (name, shape, v) = &t[i];
        let class = storage.class();
        if name == "text_projection" {
            p.tensor(class, &i.to_string(), v.len(), 0, shape, &[1, shape[0]]);
        } else {
            let mut stride = vec![1; shape.len()];
            for a in (0..shape.len().saturating_sub(1)).rev() {
                stride[a] = stride[a + 1] * shape[a + 1];
            }
            p.tensor(class, &i.to_string(), v.len(), 0, shape, &stride);
        }
    }
    if state_dict {
        // `torch.save(model.state_dict())`: an OrderedDict of the flat names.
        p.global("collections", "OrderedDict");
        p.out.extend(b")R(");
        for (i, (name, ..)) in tensors.iter().enumerate() {
            p.str(name);
            leaf(&mut p, storage, i, &tensors);
        }
        p.out.push(b'u');
    } else {
        module(&mut p, storage, "CLIP", &root, &tensors);
    }
    edit(&mut p);
    p.out.push(b'.');
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut put = |name: &str, data: &[u8]| {
        zip.start_file(format!("ViT-B-32/{name}"), opts).unwrap();
        std::io::Write::write_all(&mut zip, data).unwrap();
    };
    put("version", b"3\n");
    put("byteorder", b"little");
    put("data.pkl", &p.out);
    put("constants.pkl", b"\x80\x02).");
    for (i, (name, shape, v)) in tensors.iter().enumerate() {
        // The transposed view's storage holds the matrix column by column.
        let stored: Vec<f32> = if name == "text_projection" {
            let (rows, cols) = (shape[0], shape[1]);
            (0..rows * cols)
                .map(|j| v[(j % rows) * cols + j / rows])
                .collect()
        } else {
            v.clone()
        };
        let raw: Vec<u8> = match storage {
            Storage::Float => stored.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Storage::Half => stored
                .iter()
                .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
                .collect(),
        };
        put(&format!("data/{i}"), &raw);
    }
    zip.finish().unwrap().into_inner()
}
