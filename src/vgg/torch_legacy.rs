//! A strict reader for the legacy (non-zip) `torch.save` format, enough for a dict of tensors.
//!
//! The file is five records back to back: a pickled magic number, a pickled protocol version, a
//! pickled system-info dict, the pickled object (whose tensors refer to storages by persistent id),
//! and a pickled list of storage keys. The raw storages follow in the order of that list, each an
//! int64 element count and then the little-endian elements.
//!
//! Only the pickle opcodes that `torch.save` emits at protocol 2 for such a dict are understood
//! (including the Python 2 forms in older files such as lpips' weights), and only the globals that
//! rebuild tensors: anything else is refused rather than guessed at. Every
//! size a header declares is checked against the bytes actually present before it is used, so a
//! corrupt or hostile file gives an error, never a panic or a huge allocation.
//!
//! The same pickles open the zip archives of PyTorch >= 1.6 ([`read_zip`]): `torch.save`'s
//! (a state dict, e.g. open_clip's `.bin`) and TorchScript's `torch.jit.save` (OpenAI's
//! `ViT-B-32.pt`), whose `data.pkl` is a tree of module objects (`__torch__.*` classes rebuilt by
//! NEWOBJ and BUILD, as torch's C++ `Pickler` writes them) holding the tensors, their storages the
//! archive's `data/N` entries.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::rc::Rc;

use crate::error::{Error, Result};

/// `torch.serialization.MAGIC_NUMBER`.
const MAGIC_NUMBER: i128 = 0x1950a86a20f9469cfc6c;
/// `torch.serialization.PROTOCOL_VERSION`.
const PROTOCOL_VERSION: i128 = 1001;
/// Longest `module\nname\n` line of a GLOBAL we accept; real ones are a few dozen bytes.
const MAX_GLOBAL_LINE: usize = 256;

/// The element types of the storages this reader understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// `torch.uint8` (`ByteStorage`), one byte per element.
    U8,
    /// `torch.float16` (`HalfStorage`), IEEE half precision.
    F16,
    /// `torch.float32` (`FloatStorage`).
    F32,
    /// `torch.float64` (`DoubleStorage`).
    F64,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::F16 => 2,
            DType::F32 => 4,
            DType::F64 => 8,
        }
    }

    fn from_storage_class(name: &str) -> Option<Self> {
        match name {
            "ByteStorage" => Some(DType::U8),
            "HalfStorage" => Some(DType::F16),
            "FloatStorage" => Some(DType::F32),
            "DoubleStorage" => Some(DType::F64),
            _ => None,
        }
    }
}

/// A tensor read from the file: its elements are gathered into row-major order, little-endian.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    dtype: DType,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl Tensor {
    /// Element type of the tensor's storage.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Size of each dimension, outermost first; empty for a scalar.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Number of elements (the product of the shape).
    pub fn numel(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    /// The elements of a `uint8` tensor; `None` for any other type.
    pub fn as_u8(&self) -> Option<&[u8]> {
        (self.dtype == DType::U8).then_some(&self.data[..])
    }

    /// The elements of a floating-point tensor, widened or narrowed to f32; `None` for `uint8`,
    /// whose values are indices or pixels rather than quantities.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        let d = &self.data;
        match self.dtype {
            DType::U8 => None,
            DType::F16 => Some(
                d.chunks_exact(2)
                    .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                    .collect(),
            ),
            DType::F32 => Some(
                d.chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
            DType::F64 => Some(
                d.chunks_exact(8)
                    .map(|b| {
                        f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
                    })
                    .collect(),
            ),
        }
    }
}

/// Reads a legacy `torch.save` file holding a dict (or OrderedDict) of tensors keyed by name.
pub fn read_file(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    read_bytes(&bytes, path)
}

/// Parses the bytes of a legacy `torch.save` file; `origin` names it in error messages.
pub fn read_bytes(bytes: &[u8], origin: &Path) -> Result<BTreeMap<String, Tensor>> {
    if bytes.starts_with(b"PK\x03\x04") {
        return Err(Error::format(
            origin,
            "this is a zip-format torch.save file (the PyTorch >= 1.6 default), not the legacy \
             format; re-save it with `_use_new_zipfile_serialization=False` or convert it to \
             safetensors",
        ));
    }
    if !bytes.starts_with(b"\x80\x02\x8a") {
        return Err(Error::format(
            origin,
            "not a legacy torch.save file (it does not start with a pickled magic number)",
        ));
    }
    let mut r = Reader {
        buf: bytes,
        pos: 0,
        origin,
        what: "legacy torch file",
        file_len: bytes.len(),
    };

    match unpickle(&mut r)?.0 {
        Value::Int(MAGIC_NUMBER) => {}
        _ => return Err(r.err("wrong magic number: not a legacy torch.save file")),
    }
    match unpickle(&mut r)?.0 {
        Value::Int(PROTOCOL_VERSION) => {}
        Value::Int(v) => {
            return Err(r.err(format!(
                "torch serialization protocol {v}, only {PROTOCOL_VERSION} is supported"
            )))
        }
        _ => return Err(r.err("the protocol version is not an integer")),
    }
    let (sys_info, heap) = unpickle(&mut r)?;
    check_sys_info(&r, &heap, sys_info)?;
    let (object, heap) = unpickle(&mut r)?;
    let tensors = tensor_dict(&r, &heap, object)?;
    let (keys, heap) = unpickle(&mut r)?;
    let keys = storage_keys(&r, &heap, keys)?;
    let storages = read_storages(&mut r, &tensors, &keys)?;
    if r.pos != bytes.len() {
        return Err(r.err(format!(
            "{} unexpected bytes after the last storage",
            bytes.len() - r.pos
        )));
    }

    tensors
        .into_iter()
        .map(|(name, t)| {
            let storage = storages[&t.storage.key];
            let tensor = gather(&r, &name, &t, storage)?;
            Ok((name, tensor))
        })
        .collect()
}

/// The sys-info dict must say little-endian: the storages are read as such.
fn check_sys_info(r: &Reader, heap: &Heap, v: Value) -> Result<()> {
    let Value::Dict(d) = v else {
        return Err(r.err("the system-info record is not a dict"));
    };
    match heap.dicts[d].get(&Key::Str("little_endian".into())) {
        Some(Value::Bool(true)) => Ok(()),
        Some(Value::Bool(false)) => Err(r.err("the file was written on a big-endian machine")),
        _ => Err(r.err("the system-info dict has no `little_endian` flag")),
    }
}

fn tensor_dict(r: &Reader, heap: &Heap, v: Value) -> Result<BTreeMap<String, Rc<TensorRef>>> {
    let Value::Dict(d) = v else {
        return Err(r.err("the saved object is not a dict of tensors"));
    };
    heap.dicts[d]
        .iter()
        .map(|(k, v)| match (k, v) {
            (Key::Str(name), Value::Tensor(t)) => Ok((name.to_string(), t.clone())),
            (Key::Str(name), _) => Err(r.err(format!("entry `{name}` is not a tensor"))),
            (Key::Int(i), _) => Err(r.err(format!("the dict has a non-string key {i}"))),
        })
        .collect()
}

fn storage_keys(r: &Reader, heap: &Heap, v: Value) -> Result<Vec<Rc<str>>> {
    let Value::List(l) = v else {
        return Err(r.err("the storage-key record is not a list"));
    };
    heap.lists[l]
        .iter()
        .map(|k| match k {
            Value::Str(s) => Ok(s.clone()),
            _ => Err(r.err("a storage key is not a string")),
        })
        .collect()
}

/// Reads the raw storages that follow the pickles, checking each against what the tensors declared.
fn read_storages<'a>(
    r: &mut Reader<'a>,
    tensors: &BTreeMap<String, Rc<TensorRef>>,
    keys: &[Rc<str>],
) -> Result<HashMap<Rc<str>, &'a [u8]>> {
    let mut declared: HashMap<&str, &StorageRef> = HashMap::new();
    for (name, t) in tensors {
        let s = &*t.storage;
        match declared.insert(&*s.key, s) {
            Some(prev) if prev.dtype != s.dtype || prev.numel != s.numel => {
                return Err(r.err(format!(
                    "tensor `{name}` disagrees with another about storage {}",
                    s.key
                )))
            }
            _ => {}
        }
    }
    let mut out: HashMap<Rc<str>, &'a [u8]> = HashMap::new();
    for key in keys {
        let Some(s) = declared.get(&**key) else {
            return Err(r.err(format!("storage {key} is listed but no tensor uses it")));
        };
        let count = r.i64()?;
        if usize::try_from(count).ok() != Some(s.numel) {
            return Err(r.err(format!(
                "storage {key} holds {count} elements but its tensors declared {}",
                s.numel
            )));
        }
        // `numel` fits in the file (checked when the persistent id was read), so this cannot overflow.
        let data = r.take(s.numel * s.dtype.size())?;
        if out.insert(key.clone(), data).is_some() {
            return Err(r.err(format!("storage {key} is listed twice")));
        }
    }
    if let Some(missing) = declared.keys().find(|k| !out.contains_key(**k)) {
        return Err(r.err(format!("storage {missing} is used but not in the file")));
    }
    Ok(out)
}

/// Copies a tensor's elements out of its storage in row-major order, following its strides.
fn gather(r: &Reader, name: &str, t: &TensorRef, storage: &[u8]) -> Result<Tensor> {
    let dtype = t.storage.dtype;
    let size = dtype.size();
    let bad = |msg: String| r.err(format!("tensor `{name}`: {msg}"));
    let numel = t
        .shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .filter(|&n| n.saturating_mul(size) <= r.file_len)
        .ok_or_else(|| bad(format!("shape {:?} is larger than the file", t.shape)))?;
    if numel == 0 {
        return Ok(Tensor {
            dtype,
            shape: t.shape.clone(),
            data: Vec::new(),
        });
    }
    // The furthest element the view reaches must lie inside the storage.
    let last = t
        .shape
        .iter()
        .zip(&t.stride)
        .try_fold(t.offset, |acc, (&d, &s)| {
            (d - 1).checked_mul(s).and_then(|x| acc.checked_add(x))
        });
    if !matches!(last, Some(l) if l < t.storage.numel) {
        return Err(bad(format!(
            "offset {} with shape {:?} and stride {:?} reaches past its storage of {} elements",
            t.offset, t.shape, t.stride, t.storage.numel
        )));
    }

    let contiguous = {
        let mut expect = 1usize;
        t.shape.iter().zip(&t.stride).rev().all(|(&d, &s)| {
            let ok = d == 1 || s == expect;
            expect *= d;
            ok
        })
    };
    let data = if contiguous {
        storage[t.offset * size..(t.offset + numel) * size].to_vec()
    } else {
        let mut data = Vec::with_capacity(numel * size);
        let mut index = vec![0usize; t.shape.len()];
        let mut at = t.offset;
        for _ in 0..numel {
            data.extend_from_slice(&storage[at * size..(at + 1) * size]);
            // Odometer step over the multi-index, keeping `at` equal to offset + Σ index·stride.
            for axis in (0..index.len()).rev() {
                index[axis] += 1;
                at += t.stride[axis];
                if index[axis] < t.shape[axis] {
                    break;
                }
                at -= t.stride[axis] * t.shape[axis];
                index[axis] = 0;
            }
        }
        data
    };
    Ok(Tensor {
        dtype,
        shape: t.shape.clone(),
        data,
    })
}

/// A storage as named by a persistent id: its data arrives after the pickles.
#[derive(Debug)]
struct StorageRef {
    key: Rc<str>,
    dtype: DType,
    numel: usize,
}

/// What `_rebuild_tensor_v2(storage, offset, size, stride, ...)` describes.
#[derive(Debug)]
struct TensorRef {
    storage: Rc<StorageRef>,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

/// The callables a GLOBAL may name.
#[derive(Clone, Debug)]
enum Global {
    RebuildTensorV2,
    OrderedDict,
    Storage(DType),
    /// A TorchScript class (`__torch__.…`), instantiated by NEWOBJ.
    Class,
}

/// Dict keys: strings and integers are all a state dict or the sys-info record use.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Key {
    Str(Rc<str>),
    Int(i128),
}

/// A pickled value. Containers are indices into the pickle's [`Heap`], so they are shared and
/// mutable as in Python (a memoised dict filled later is the same dict), and however deeply a
/// hostile file nests them, no drop or lookup recurses.
#[derive(Clone, Debug)]
enum Value {
    None,
    Bool(bool),
    Int(i128),
    /// A float (a TorchScript module's dropout, say): no weight, so its value is not kept.
    Float,
    Str(Rc<str>),
    Tuple(usize),
    List(usize),
    Dict(usize),
    /// A TorchScript object: its attributes are the dict its BUILD set.
    Object(usize),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

/// The containers one pickle built.
#[derive(Default)]
struct Heap {
    tuples: Vec<Vec<Value>>,
    lists: Vec<Vec<Value>>,
    dicts: Vec<BTreeMap<Key, Value>>,
    /// Each object's attribute dict, once BUILD has set it.
    objects: Vec<Option<usize>>,
}

impl Heap {
    fn tuple(&mut self, items: Vec<Value>) -> Value {
        self.tuples.push(items);
        Value::Tuple(self.tuples.len() - 1)
    }

    fn list(&mut self) -> Value {
        self.lists.push(Vec::new());
        Value::List(self.lists.len() - 1)
    }

    fn dict(&mut self, entries: BTreeMap<Key, Value>) -> Value {
        self.dicts.push(entries);
        Value::Dict(self.dicts.len() - 1)
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    origin: &'a Path,
    /// What is being read, for errors: the legacy file or an archive's pickle.
    what: &'a str,
    /// The file's size: no storage, size or offset a pickle declares can be larger.
    file_len: usize,
}

impl<'a> Reader<'a> {
    fn err(&self, msg: impl std::fmt::Display) -> Error {
        Error::format(
            self.origin,
            format!("{}, byte {}: {msg}", self.what, self.pos),
        )
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                self.err(format!(
                    "truncated: {n} bytes needed, {} left",
                    self.buf.len() - self.pos
                ))
            })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.array::<1>()?[0])
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn i64(&mut self) -> Result<i64> {
        Ok(i64::from_le_bytes(self.array()?))
    }

    /// Reads `module\nname\n` of a GLOBAL.
    fn global_line(&mut self) -> Result<&'a str> {
        let rest = &self.buf[self.pos..];
        let end = rest
            .iter()
            .take(MAX_GLOBAL_LINE)
            .position(|&b| b == b'\n')
            .ok_or_else(|| self.err("unterminated GLOBAL name"))?;
        let line =
            std::str::from_utf8(&rest[..end]).map_err(|_| self.err("GLOBAL name is not UTF-8"))?;
        self.pos += end + 1;
        Ok(line)
    }
}

/// Runs one pickle, from its PROTO opcode to its STOP, and returns the object it built.
fn unpickle(r: &mut Reader) -> Result<(Value, Heap)> {
    let mut heap = Heap::default();
    let mut stack: Vec<Value> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();

    fn pop(r: &Reader, stack: &mut Vec<Value>) -> Result<Value> {
        stack.pop().ok_or_else(|| r.err("pickle stack underflow"))
    }
    fn pop_mark(r: &Reader, stack: &mut Vec<Value>, marks: &mut Vec<usize>) -> Result<Vec<Value>> {
        let m = marks.pop().ok_or_else(|| r.err("pickle MARK missing"))?;
        if m > stack.len() {
            return Err(r.err("pickle MARK above the stack"));
        }
        Ok(stack.split_off(m))
    }
    fn set_items(r: &Reader, heap: &mut Heap, stack: &[Value], items: Vec<Value>) -> Result<()> {
        if !items.len().is_multiple_of(2) {
            return Err(r.err("SETITEMS with an odd number of items"));
        }
        let Some(&Value::Dict(d)) = stack.last() else {
            return Err(r.err("SETITEM on something that is not a dict"));
        };
        let d = &mut heap.dicts[d];
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.insert(dict_key(r, k)?, v);
        }
        Ok(())
    }

    if r.u8()? != 0x80 {
        return Err(r.err("a pickle must start with PROTO"));
    }
    match r.u8()? {
        2 => {}
        p => return Err(r.err(format!("pickle protocol {p}, only protocol 2 is supported"))),
    }

    loop {
        let at = r.pos;
        let op = r.u8()?;
        let v = match op {
            b'.' => {
                // STOP: the pickle must have built exactly one object.
                if !marks.is_empty() || stack.len() != 1 {
                    return Err(r.err("pickle STOP with an unbalanced stack"));
                }
                return Ok((pop(r, &mut stack)?, heap));
            }
            b'(' => {
                marks.push(stack.len());
                continue;
            }
            b')' => heap.tuple(Vec::new()),
            b't' => heap.tuple(pop_mark(r, &mut stack, &mut marks)?),
            0x85..=0x87 => {
                let n = usize::from(op - 0x84);
                if stack.len() < n {
                    return Err(r.err("pickle stack underflow"));
                }
                let items = stack.split_off(stack.len() - n);
                heap.tuple(items)
            }
            b'}' => heap.dict(BTreeMap::new()),
            b']' => heap.list(),
            b'N' => Value::None,
            0x88 => Value::Bool(true),
            0x89 => Value::Bool(false),
            b'K' => Value::Int(r.u8()?.into()),
            b'M' => Value::Int(u16::from_le_bytes(r.array()?).into()),
            b'J' => Value::Int(i32::from_le_bytes(r.array()?).into()),
            0x8a => {
                // LONG1: little-endian two's complement of n bytes; 16 covers the magic number.
                let n = usize::from(r.u8()?);
                if n > 16 {
                    return Err(r.err(format!("LONG1 of {n} bytes is too large")));
                }
                let bytes = r.take(n)?;
                let fill = if bytes.last().is_some_and(|&b| b & 0x80 != 0) {
                    0xff
                } else {
                    0
                };
                let mut a = [fill; 16];
                a[..n].copy_from_slice(bytes);
                Value::Int(i128::from_le_bytes(a))
            }
            b'X' | b'U' => {
                // BINUNICODE, or SHORT_BINSTRING as files saved from Python 2 hold their names.
                let n = if op == b'X' {
                    r.u32()? as usize
                } else {
                    r.u8()?.into()
                };
                let s =
                    std::str::from_utf8(r.take(n)?).map_err(|_| r.err("string is not UTF-8"))?;
                Value::Str(s.into())
            }
            b'b' => {
                // BUILD: a TorchScript object gets its attributes; a state dict's OrderedDict
                // sets its `_metadata` attribute (module versions), which says nothing about
                // the tensors.
                let state = pop(r, &mut stack)?;
                match (stack.last(), state) {
                    (Some(&Value::Object(o)), Value::Dict(d)) if heap.objects[o].is_none() => {
                        heap.objects[o] = Some(d);
                    }
                    (Some(Value::Dict(_)), Value::Dict(_)) => {}
                    _ => {
                        return Err(r.err(
                            "BUILD is only understood for a dict's or a new TorchScript \
                             object's attributes",
                        ))
                    }
                }
                continue;
            }
            0x81 => {
                // NEWOBJ of a TorchScript class with no arguments.
                let args = pop(r, &mut stack)?;
                let class = pop(r, &mut stack)?;
                let no_args = matches!(args, Value::Tuple(t) if heap.tuples[t].is_empty());
                if !matches!(class, Value::Global(Global::Class)) || !no_args {
                    return Err(r.err("NEWOBJ is only understood for a TorchScript class, `cls()`"));
                }
                heap.objects.push(None);
                Value::Object(heap.objects.len() - 1)
            }
            b'G' => {
                r.array::<8>()?;
                Value::Float
            }
            b'q' | b'r' => {
                let i = if op == b'q' { r.u8()?.into() } else { r.u32()? };
                let top = stack
                    .last()
                    .ok_or_else(|| r.err("memo PUT on an empty stack"))?;
                memo.insert(i, top.clone());
                continue;
            }
            b'h' | b'j' => {
                let i = if op == b'h' { r.u8()?.into() } else { r.u32()? };
                memo.get(&i)
                    .cloned()
                    .ok_or_else(|| r.err(format!("memo GET of unset entry {i}")))?
            }
            b'a' => {
                let item = pop(r, &mut stack)?;
                let Some(&Value::List(l)) = stack.last() else {
                    return Err(r.err("APPEND to something that is not a list"));
                };
                heap.lists[l].push(item);
                continue;
            }
            b'e' => {
                let items = pop_mark(r, &mut stack, &mut marks)?;
                let Some(&Value::List(l)) = stack.last() else {
                    return Err(r.err("APPENDS to something that is not a list"));
                };
                heap.lists[l].extend(items);
                continue;
            }
            b's' => {
                let v = pop(r, &mut stack)?;
                let k = pop(r, &mut stack)?;
                set_items(r, &mut heap, &stack, vec![k, v])?;
                continue;
            }
            b'u' => {
                let items = pop_mark(r, &mut stack, &mut marks)?;
                set_items(r, &mut heap, &stack, items)?;
                continue;
            }
            b'c' => {
                let module = r.global_line()?;
                let name = r.global_line()?;
                Value::Global(global(r, module, name)?)
            }
            b'R' => {
                let args = pop(r, &mut stack)?;
                let f = pop(r, &mut stack)?;
                reduce(r, &mut heap, f, args)?
            }
            b'Q' => {
                let pid = pop(r, &mut stack)?;
                persistent_storage(r, &heap, pid)?
            }
            _ => {
                r.pos = at;
                return Err(r.err(format!(
                    "unsupported pickle opcode 0x{op:02x}: only the protocol-2 subset that \
                     torch.save writes for a dict of tensors is understood"
                )));
            }
        };
        stack.push(v);
    }
}

fn dict_key(r: &Reader, v: Value) -> Result<Key> {
    match v {
        Value::Str(s) => Ok(Key::Str(s)),
        Value::Int(i) => Ok(Key::Int(i)),
        _ => Err(r.err("unsupported dict key type")),
    }
}

fn global(r: &Reader, module: &str, name: &str) -> Result<Global> {
    let g = match (module, name) {
        ("torch._utils", "_rebuild_tensor_v2") => Some(Global::RebuildTensorV2),
        ("collections", "OrderedDict") => Some(Global::OrderedDict),
        ("torch", storage) => DType::from_storage_class(storage).map(Global::Storage),
        (m, _) if m == "__torch__" || m.starts_with("__torch__.") => Some(Global::Class),
        _ => None,
    };
    g.ok_or_else(|| {
        r.err(format!(
            "unsupported global `{module}.{name}`: only dicts of tensors with Byte, Half, Float or \
             Double storages, and TorchScript's own classes, can be read"
        ))
    })
}

fn int(r: &Reader, v: &Value, what: &str) -> Result<usize> {
    match v {
        Value::Int(i) => usize::try_from(*i)
            .ok()
            .filter(|&n| n <= r.file_len)
            .ok_or_else(|| r.err(format!("{what} {i} is out of range"))),
        _ => Err(r.err(format!("{what} is not an integer"))),
    }
}

fn ints(r: &Reader, heap: &Heap, v: &Value, what: &str) -> Result<Vec<usize>> {
    match *v {
        Value::Tuple(t) => heap.tuples[t].iter().map(|x| int(r, x, what)).collect(),
        _ => Err(r.err(format!("{what} is not a tuple"))),
    }
}

fn is_empty_dict(heap: &Heap, v: &Value) -> bool {
    matches!(*v, Value::Dict(d) if heap.dicts[d].is_empty())
}

fn reduce(r: &Reader, heap: &mut Heap, f: Value, args: Value) -> Result<Value> {
    let Value::Tuple(args) = args else {
        return Err(r.err("REDUCE arguments are not a tuple"));
    };
    let args = &heap.tuples[args];
    match f {
        Value::Global(Global::OrderedDict) => {
            // `OrderedDict()`, or `OrderedDict([[key, value], ...])` as Python 2 pickled it.
            let pairs = match args[..] {
                [] => Vec::new(),
                [Value::List(items)] => heap.lists[items]
                    .iter()
                    .map(|pair| match *pair {
                        Value::List(p) => Some(&heap.lists[p]),
                        Value::Tuple(p) => Some(&heap.tuples[p]),
                        _ => None,
                    })
                    .map(|pair| match pair.map(|p| &p[..]) {
                        Some([k, v]) => Ok((k.clone(), v.clone())),
                        _ => Err(r.err("OrderedDict item is not a (key, value) pair")),
                    })
                    .collect::<Result<Vec<_>>>()?,
                _ => return Err(r.err("OrderedDict called with unexpected arguments")),
            };
            let entries = pairs
                .into_iter()
                .map(|(k, v)| Ok((dict_key(r, k)?, v)))
                .collect::<Result<_>>()?;
            Ok(heap.dict(entries))
        }
        Value::Global(Global::RebuildTensorV2) => {
            // (storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata])
            let (storage, offset, size, stride, hooks, metadata) = match &args[..] {
                [s, o, sz, st, Value::Bool(_), h] => (s, o, sz, st, h, None),
                [s, o, sz, st, Value::Bool(_), h, m] => (s, o, sz, st, h, Some(m)),
                _ => return Err(r.err("_rebuild_tensor_v2 called with unexpected arguments")),
            };
            let Value::Storage(storage) = storage else {
                return Err(r.err("_rebuild_tensor_v2 without a storage"));
            };
            let no_hooks = matches!(hooks, Value::None) || is_empty_dict(heap, hooks);
            if !no_hooks
                || metadata.is_some_and(|m| !matches!(m, Value::None) && !is_empty_dict(heap, m))
            {
                return Err(r.err("tensors with backward hooks or metadata are not supported"));
            }
            let shape = ints(r, heap, size, "tensor size")?;
            let stride = ints(r, heap, stride, "tensor stride")?;
            if shape.len() != stride.len() {
                return Err(r.err("tensor size and stride differ in length"));
            }
            Ok(Value::Tensor(Rc::new(TensorRef {
                storage: storage.clone(),
                offset: int(r, offset, "storage offset")?,
                shape,
                stride,
            })))
        }
        _ => Err(r.err("REDUCE of something other than a tensor or an empty OrderedDict")),
    }
}

/// BINPERSID of `('storage', StorageClass, key, location, numel, view_metadata)`.
fn persistent_storage(r: &Reader, heap: &Heap, pid: Value) -> Result<Value> {
    let Value::Tuple(t) = pid else {
        return Err(r.err("persistent id is not a tuple"));
    };
    let t = &heap.tuples[t];
    // The legacy format adds a sixth element, the view metadata; the zip format has five.
    let (kind, dtype, key, numel) = match &t[..] {
        [Value::Str(kind), Value::Global(Global::Storage(dtype)), Value::Str(key), Value::Str(_location), numel]
        | [Value::Str(kind), Value::Global(Global::Storage(dtype)), Value::Str(key), Value::Str(_location), numel, Value::None] => {
            (kind, dtype, key, numel)
        }
        _ => {
            return Err(r.err(
                "persistent id is not ('storage', type, key, location, numel[, None]); storage \
                 views are not supported",
            ))
        }
    };
    if &**kind != "storage" {
        return Err(r.err(format!(
            "persistent id of kind `{kind}`, expected `storage`"
        )));
    }
    let numel = int(r, numel, "storage size")?;
    if numel.saturating_mul(dtype.size()) > r.file_len {
        return Err(r.err(format!(
            "storage {key} declares {numel} elements, more than the file holds"
        )));
    }
    Ok(Value::Storage(Rc::new(StorageRef {
        key: key.clone(),
        dtype: *dtype,
        numel,
    })))
}

/// The most objects deep a TorchScript module tree may nest (ViT-B/32's is five).
const MAX_DEPTH: usize = 32;

/// Reads a PyTorch zip archive (`torch.save` since 1.6, or `torch.jit.save`): the tensors of its
/// `data.pkl`, a state dict or a TorchScript module tree whose tensors are named by their
/// attribute paths (`visual.conv1.weight`), as the module's `state_dict()` names them.
pub fn read_zip(bytes: &[u8], origin: &Path) -> Result<BTreeMap<String, Tensor>> {
    let bad = |msg: String| Error::format(origin, format!("torch zip archive: {msg}"));
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| bad(format!("not a readable zip: {e}")))?;
    let pickles: Vec<String> = zip
        .file_names()
        .filter(|n| n.split('/').count() == 2 && n.ends_with("/data.pkl"))
        .map(str::to_string)
        .collect();
    let [pickle] = &pickles[..] else {
        return Err(bad(format!(
            "expected one `<name>/data.pkl`, found {}: not a torch.save or torch.jit.save archive",
            pickles.len()
        )));
    };
    let root = pickle.trim_end_matches("data.pkl").to_string();
    let mut entry = |name: &str, limit: u64| -> Result<Option<Vec<u8>>> {
        let mut f = match zip.by_name(name) {
            Ok(f) => f,
            Err(zip::result::ZipError::FileNotFound) => return Ok(None),
            Err(e) => return Err(bad(format!("{name}: {e}"))),
        };
        if f.size() > limit {
            return Err(bad(format!(
                "{name} is {} bytes, more than {limit}",
                f.size()
            )));
        }
        let mut data = Vec::with_capacity(f.size() as usize);
        std::io::Read::read_to_end(&mut f, &mut data).map_err(|e| bad(format!("{name}: {e}")))?;
        Ok(Some(data))
    };
    // Entries are stored, so none can be larger than the archive.
    let limit = bytes.len() as u64;
    if let Some(order) = entry(&format!("{root}byteorder"), 16)? {
        if order != b"little" {
            return Err(bad("the storages are not little-endian".into()));
        }
    }
    let data = entry(pickle, limit)?.expect("listed above");
    let mut r = Reader {
        buf: &data,
        pos: 0,
        origin,
        what: pickle,
        file_len: bytes.len(),
    };
    let (object, heap) = unpickle(&mut r)?;
    if r.pos != data.len() {
        return Err(r.err("bytes after the pickle's STOP"));
    }
    let mut named = BTreeMap::new();
    let mut seen = std::collections::HashSet::new();
    collect_tensors(&r, &heap, &object, "", 0, &mut seen, &mut named)?;
    if named.is_empty() {
        return Err(bad(format!("{pickle} holds no tensors")));
    }
    let mut storages: HashMap<Rc<str>, Vec<u8>> = HashMap::new();
    named
        .into_iter()
        .map(|(name, t)| {
            let key = &t.storage.key;
            if !storages.contains_key(key) {
                let path = format!("{root}data/{key}");
                let bytes = entry(&path, limit)?
                    .ok_or_else(|| bad(format!("tensor `{name}`: storage {path} is missing")))?;
                let want = t.storage.numel * t.storage.dtype.size();
                if bytes.len() != want {
                    return Err(bad(format!(
                        "storage {path} holds {} bytes, its tensors declared {want}",
                        bytes.len()
                    )));
                }
                storages.insert(key.clone(), bytes);
            }
            let tensor = gather(&r, &name, &t, &storages[key])?;
            Ok((name, tensor))
        })
        .collect()
}

/// The tensors under `v` by dotted path: a dict's string keys and an object's attributes are
/// path segments; other values (a module's ints, flags, None) hold no weights. A module tree
/// shares no dict, so one reached twice (which could make the walk exponential) is refused.
fn collect_tensors(
    r: &Reader,
    heap: &Heap,
    v: &Value,
    prefix: &str,
    depth: usize,
    seen: &mut std::collections::HashSet<usize>,
    out: &mut BTreeMap<String, Rc<TensorRef>>,
) -> Result<()> {
    if depth > MAX_DEPTH {
        return Err(r.err(format!("objects nested more than {MAX_DEPTH} deep")));
    }
    let dict = match *v {
        Value::Tensor(ref t) => {
            out.insert(prefix.to_string(), t.clone());
            return Ok(());
        }
        Value::Dict(d) => d,
        Value::Object(o) => {
            heap.objects[o].ok_or_else(|| r.err(format!("`{prefix}` was never built")))?
        }
        _ => return Ok(()),
    };
    if !seen.insert(dict) {
        return Err(r.err(format!("`{prefix}` is reached twice: not a module tree")));
    }
    for (k, v) in &heap.dicts[dict] {
        let Key::Str(k) = k else { continue };
        let path = if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        };
        collect_tensors(r, heap, v, &path, depth + 1, seen, out)?;
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// One tensor of a synthetic file: a view of storage `key`.
    pub(crate) struct TensorSpec<'a> {
        pub name: &'a str,
        pub key: &'a str,
        pub offset: usize,
        pub shape: &'a [usize],
        pub stride: &'a [usize],
    }

    /// One storage of a synthetic file: its class (`FloatStorage`, ...) and raw elements.
    pub(crate) struct StorageSpec<'a> {
        pub key: &'a str,
        pub class: &'a str,
        pub numel: usize,
        pub data: Vec<u8>,
    }

    /// Hand-assembled protocol-2 pickle, opcode by opcode, as `torch.save` writes them.
    struct Pickle(Vec<u8>);

    impl Pickle {
        fn new() -> Self {
            Pickle(vec![0x80, 2])
        }
        fn op(&mut self, bytes: &[u8]) -> &mut Self {
            self.0.extend_from_slice(bytes);
            self
        }
        fn str(&mut self, s: &str) -> &mut Self {
            self.op(b"X")
                .op(&(s.len() as u32).to_le_bytes())
                .op(s.as_bytes())
        }
        fn int(&mut self, i: usize) -> &mut Self {
            match i {
                0..=0xff => self.op(&[b'K', i as u8]),
                0x100..=0xffff => self.op(b"M").op(&(i as u16).to_le_bytes()),
                _ => self.op(b"J").op(&(i as i32).to_le_bytes()),
            }
        }
        fn ints(&mut self, v: &[usize]) -> &mut Self {
            self.op(b"(");
            for &i in v {
                self.int(i);
            }
            self.op(b"t")
        }
        fn global(&mut self, module: &str, name: &str) -> &mut Self {
            self.op(b"c")
                .op(module.as_bytes())
                .op(b"\n")
                .op(name.as_bytes())
                .op(b"\n")
        }
        fn stop(&mut self) -> Vec<u8> {
            self.op(b".");
            std::mem::take(&mut self.0)
        }
    }

    /// A complete legacy file: magic, protocol, sys info, a dict of tensors, the storage keys
    /// (in `storages` order) and the storages' data.
    pub(crate) fn legacy_file(tensors: &[TensorSpec], storages: &[StorageSpec]) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend(
            Pickle::new()
                .op(&[0x8a, 10])
                .op(&MAGIC_NUMBER.to_le_bytes()[..10])
                .stop(),
        );
        out.extend(Pickle::new().int(1001).stop());
        out.extend(
            Pickle::new()
                .op(b"}q\x00(")
                .str("protocol_version")
                .int(1001)
                .str("little_endian")
                .op(b"\x88")
                .str("type_sizes")
                .op(b"}(")
                .str("long")
                .int(4)
                .op(b"uu")
                .stop(),
        );

        let mut obj = Pickle::new();
        obj.op(b"}(");
        for (i, t) in tensors.iter().enumerate() {
            let s = storages.iter().find(|s| s.key == t.key).unwrap();
            obj.str(t.name);
            // Memoise the rebuild function once and fetch it afterwards, as torch does.
            if i == 0 {
                obj.global("torch._utils", "_rebuild_tensor_v2")
                    .op(b"q\x01");
            } else {
                obj.op(b"h\x01");
            }
            obj.op(b"((")
                .str("storage")
                .global("torch", s.class)
                .str(s.key)
                .str("cpu")
                .int(s.numel)
                .op(b"NtQ")
                .int(t.offset)
                .ints(t.shape)
                .ints(t.stride)
                .op(b"\x89")
                .global("collections", "OrderedDict")
                .op(b")RtR");
        }
        out.extend(obj.op(b"u").stop());

        let mut keys = Pickle::new();
        keys.op(b"](");
        for s in storages {
            keys.str(s.key);
        }
        out.extend(keys.op(b"e").stop());
        for s in storages {
            out.extend((s.numel as i64).to_le_bytes());
            out.extend(&s.data);
        }
        out
    }

    fn f32_bytes(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
        v.into_iter().flat_map(f32::to_le_bytes).collect()
    }

    fn parse(bytes: &[u8]) -> Result<BTreeMap<String, Tensor>> {
        read_bytes(bytes, Path::new("synthetic.bin"))
    }

    fn parse_err(bytes: &[u8]) -> String {
        parse(bytes).unwrap_err().to_string()
    }

    /// A small file with a float matrix, a byte tensor and a transposed view sharing the floats.
    fn sample() -> Vec<u8> {
        legacy_file(
            &[
                TensorSpec {
                    name: "w",
                    key: "10",
                    offset: 0,
                    shape: &[2, 3],
                    stride: &[3, 1],
                },
                TensorSpec {
                    name: "wt",
                    key: "10",
                    offset: 0,
                    shape: &[3, 2],
                    stride: &[1, 3],
                },
                TensorSpec {
                    name: "q",
                    key: "7",
                    offset: 1,
                    shape: &[4],
                    stride: &[1],
                },
            ],
            &[
                StorageSpec {
                    key: "10",
                    class: "FloatStorage",
                    numel: 6,
                    data: f32_bytes((0..6).map(|i| i as f32)),
                },
                StorageSpec {
                    key: "7",
                    class: "ByteStorage",
                    numel: 5,
                    data: vec![9, 1, 2, 3, 255],
                },
            ],
        )
    }

    #[test]
    fn reads_float_and_byte_tensors() {
        let m = parse(&sample()).unwrap();
        assert_eq!(m.len(), 3);
        let w = &m["w"];
        assert_eq!(
            (w.dtype(), w.shape(), w.numel()),
            (DType::F32, &[2, 3][..], 6)
        );
        assert_eq!(w.to_f32().unwrap(), [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(w.as_u8(), None);
        let q = &m["q"];
        assert_eq!((q.dtype(), q.shape()), (DType::U8, &[4][..]));
        assert_eq!(q.as_u8().unwrap(), [1, 2, 3, 255]);
        assert_eq!(q.to_f32(), None);
    }

    #[test]
    fn gathers_strided_views() {
        let m = parse(&sample()).unwrap();
        assert_eq!(m["wt"].shape(), [3, 2]);
        assert_eq!(m["wt"].to_f32().unwrap(), [0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);

        let data = f32_bytes((0..12).map(|i| i as f32));
        let views = [
            // Every other column of a [3, 4] matrix, from an offset.
            TensorSpec {
                name: "cols",
                key: "0",
                offset: 1,
                shape: &[3, 2],
                stride: &[4, 2],
            },
            // A broadcast row: stride 0 repeats it.
            TensorSpec {
                name: "bcast",
                key: "0",
                offset: 4,
                shape: &[2, 3],
                stride: &[0, 1],
            },
            // Size-1 axes may carry any stride and still be contiguous.
            TensorSpec {
                name: "unit",
                key: "0",
                offset: 8,
                shape: &[1, 4, 1],
                stride: &[99, 1, 7],
            },
            TensorSpec {
                name: "empty",
                key: "0",
                offset: 0,
                shape: &[0, 5],
                stride: &[5, 1],
            },
        ];
        let file = legacy_file(
            &views,
            &[StorageSpec {
                key: "0",
                class: "FloatStorage",
                numel: 12,
                data,
            }],
        );
        let m = parse(&file).unwrap();
        assert_eq!(m["cols"].to_f32().unwrap(), [1.0, 3.0, 5.0, 7.0, 9.0, 11.0]);
        assert_eq!(m["bcast"].to_f32().unwrap(), [4.0, 5.0, 6.0, 4.0, 5.0, 6.0]);
        assert_eq!(m["unit"].to_f32().unwrap(), [8.0, 9.0, 10.0, 11.0]);
        assert_eq!((m["empty"].numel(), m["empty"].shape()), (0, &[0, 5][..]));
    }

    #[test]
    fn converts_half_and_double_to_f32() {
        let half: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
            .collect();
        let double: Vec<u8> = [0.25f64, 1e10]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let file = legacy_file(
            &[
                TensorSpec {
                    name: "h",
                    key: "1",
                    offset: 0,
                    shape: &[2],
                    stride: &[1],
                },
                TensorSpec {
                    name: "d",
                    key: "2",
                    offset: 0,
                    shape: &[2],
                    stride: &[1],
                },
            ],
            &[
                StorageSpec {
                    key: "1",
                    class: "HalfStorage",
                    numel: 2,
                    data: half,
                },
                StorageSpec {
                    key: "2",
                    class: "DoubleStorage",
                    numel: 2,
                    data: double,
                },
            ],
        );
        let m = parse(&file).unwrap();
        assert_eq!(m["h"].dtype(), DType::F16);
        assert_eq!(m["h"].to_f32().unwrap(), [1.5, -2.0]);
        assert_eq!(m["d"].to_f32().unwrap(), [0.25, 1e10]);
    }

    #[test]
    fn every_truncation_is_an_error() {
        let file = sample();
        for len in 0..file.len() {
            assert!(parse(&file[..len]).is_err(), "prefix of {len} bytes parsed");
        }
    }

    #[test]
    fn no_single_byte_corruption_panics() {
        // Parsing may succeed (a flipped data byte is still a valid file); it must never panic.
        let file = sample();
        for at in 0..file.len() {
            for value in [0x00, 0x01, 0x7f, 0x80, 0xff, file[at] ^ 0x20] {
                let mut bad = file.clone();
                bad[at] = value;
                let _ = parse(&bad);
            }
        }
    }

    /// Replaces the first occurrence of `from` in `file`.
    fn patch(file: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
        let at = file
            .windows(from.len())
            .position(|w| w == from)
            .expect("pattern present");
        [&file[..at], to, &file[at + from.len()..]].concat()
    }

    #[test]
    fn rejects_foreign_files() {
        assert!(parse_err(b"PK\x03\x04rest").contains("zip-format"));
        assert!(parse_err(b"{\"not\": \"torch\"}").contains("not a legacy torch.save file"));
        let mut wrong_magic = sample();
        wrong_magic[4] ^= 1;
        assert!(parse_err(&wrong_magic).contains("wrong magic number"));
        let proto4 = patch(&sample(), b"\x80\x02M\xe9\x03", b"\x80\x04M\xe9\x03");
        assert!(parse_err(&proto4).contains("pickle protocol 4"));
        let big_endian = patch(&sample(), b"little_endian\x88", b"little_endian\x89");
        assert!(parse_err(&big_endian).contains("big-endian"));
    }

    #[test]
    fn rejects_unknown_opcodes_and_globals() {
        // SHORT_BINUNICODE is valid pickle, but of protocol 4, which torch.save does not write.
        let short = patch(&sample(), b"NtQ", b"\x8c\0tQ");
        let e = parse_err(&short);
        assert!(e.contains("unsupported pickle opcode 0x8c"), "{e}");
        let evil = patch(&sample(), b"collections\nOrderedDict\n", b"os\nsystem\n");
        let e = parse_err(&evil);
        assert!(e.contains("unsupported global `os.system`"), "{e}");
        let long = patch(&sample(), b"torch\nByteStorage\n", b"torch\nLongStorage\n");
        assert!(parse_err(&long).contains("`torch.LongStorage`"));
    }

    #[test]
    fn rejects_lying_sizes() {
        let file = sample();
        // A string length far beyond the file.
        let long_str = patch(&file, b"X\x01\0\0\0w", b"X\xff\xff\xff\x7fw");
        assert!(parse_err(&long_str).contains("truncated"));
        // A storage that claims 2^30 floats in persid.
        let huge = patch(&file, b"X\x03\0\0\0cpuK\x06N", b"X\x03\0\0\0cpuM\x2c\x01N");
        assert!(parse_err(&huge).contains("more than the file holds"));
        // The data's element count disagreeing with the declaration.
        let count_at = file.len() - 5 - 8 - 24 - 8;
        let mut wrong_count = file.clone();
        wrong_count[count_at] = 7;
        assert!(parse_err(&wrong_count).contains("holds 7 elements but its tensors declared 6"));
        // A view reaching past its storage.
        let past = patch(&file, b"K\x01(K\x04t(K\x01t", b"K\x02(K\x04t(K\x01t");
        assert!(parse_err(&past).contains("reaches past its storage"));
        // A broadcast shape bigger than the file, which stride 0 would otherwise allow.
        let wide = patch(
            &file,
            b"K\x01(K\x04t(K\x01t",
            b"K\x01(M\x2c\x01M\x2c\x01t(K\0K\0t",
        );
        assert!(parse_err(&wide).contains("larger than the file"));
        let mut trailing = file.clone();
        trailing.push(0);
        assert!(parse_err(&trailing).contains("1 unexpected bytes"));
    }

    /// The magic, protocol and sys-info records of a valid file.
    fn header() -> Vec<u8> {
        let empty = legacy_file(&[], &[]);
        let end = empty.windows(3).position(|w| w == b"uu.").unwrap() + 3;
        empty[..end].to_vec()
    }

    #[test]
    fn reads_python2_state_dicts() {
        // As lpips' weights were saved: `OrderedDict([[name, tensor]])` with byte-string names,
        // `None` for the hooks, and a BUILD that sets `_metadata`.
        let mut file = header();
        let mut obj = Pickle::new();
        obj.global("collections", "OrderedDict")
            .op(b"](](U\x01w")
            .global("torch._utils", "_rebuild_tensor_v2")
            .op(b"((U\x07storage")
            .global("torch", "FloatStorage")
            .op(b"U\x015U\x06cuda:0\x8a\x01\x03NtQ")
            .int(0)
            .ints(&[3])
            .ints(&[1])
            .op(b"\x89NtRee\x85R}U\x09_metadata}sb");
        file.extend(obj.stop());
        file.extend(Pickle::new().op(b"](U\x015e").stop());
        file.extend(3i64.to_le_bytes());
        file.extend(f32_bytes([1.0, 2.0, 3.0]));
        let m = parse(&file).unwrap();
        assert_eq!(m["w"].to_f32().unwrap(), [1.0, 2.0, 3.0]);

        let not_pair = patch(&file, b"](U\x01w", b"](U\x01wU\x01x");
        assert!(parse_err(&not_pair).contains("not a (key, value) pair"));
    }

    #[test]
    fn survives_deep_nesting() {
        assert!(parse(&legacy_file(&[], &[])).unwrap().is_empty());
        let head = &header();

        // A million nested 1-tuples.
        let mut tuples = head.to_vec();
        tuples.extend(b"\x80\x02)");
        tuples.extend(std::iter::repeat_n(0x85, 1 << 20));
        tuples.push(b'.');
        assert!(parse_err(&tuples).contains("not a dict of tensors"));

        // Lists nested through the memo: get list i-1, make list i, memoise it, append it.
        let mut lists = head.to_vec();
        lists.extend(b"\x80\x02]r\0\0\0\0");
        for i in 1u32..200_000 {
            lists.push(b'j');
            lists.extend((i - 1).to_le_bytes());
            lists.extend(b"]r");
            lists.extend(i.to_le_bytes());
            lists.push(b'a');
        }
        lists.push(b'.');
        assert!(parse_err(&lists).contains("unbalanced"));
    }

    #[test]
    fn rejects_inconsistent_structure() {
        let file = sample();
        let unbalanced = patch(&file, b"e.", b"e(.");
        assert!(parse_err(&unbalanced).contains("unbalanced"));
        let memo = patch(&file, b"h\x01", b"h\x09");
        assert!(parse_err(&memo).contains("memo GET of unset entry 9"));
        let not_storage = patch(&file, b"X\x07\0\0\0storage", b"X\x07\0\0\0storagf");
        assert!(parse_err(&not_storage).contains("expected `storage`"));
        let unlisted = patch(&file, b"X\x01\0\0\x007e.", b"X\x01\0\0\x008e.");
        assert!(parse_err(&unlisted).contains("storage 8 is listed but no tensor uses it"));
    }
}
