//! One-time conversion of the two source weight files to safetensors.
//!
//! - The FID Inception is a TorchScript archive (`default_1.pt`): a zip whose
//!   `<root>/data.pkl` pickles the module tree (`__torch__.*` objects whose state dicts
//!   hold tensors and the `stride` / `padding` attributes) and whose `<root>/data/N`
//!   entries hold the raw little-endian storages. candle's pickle machine reads the
//!   opcodes; the module tree is walked here.
//! - The I3D is a plain pickle of numpy arrays (`crate::pickle`).
//!
//! Tensor names keep the source's paths with '.' separators, layouts are unchanged
//! (torch OIHW, flax [kt, kh, kw, in, out]); the models re-lay them out at load.

use crate::pickle;
use anyhow::{bail, Context, Result};
use candle_core::pickle::{Object, Stack};
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use std::collections::HashMap;
use std::io::{Cursor, Read};

/// A tensor ready to be written: dtype, shape, little-endian bytes.
pub(crate) struct RawTensor {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl RawTensor {
    fn i64s(v: &[i64]) -> Self {
        Self { dtype: Dtype::I64, shape: vec![v.len()], data: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
    }
}

/// Serializes `tensors` to safetensors bytes with `metadata` in the header.
pub(crate) fn to_safetensors(tensors: &[(String, RawTensor)], metadata: HashMap<String, String>) -> Result<Vec<u8>> {
    let views = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), TensorView::new(t.dtype, t.shape.clone(), &t.data)?)))
        .collect::<Result<Vec<_>>>()?;
    Ok(safetensors::serialize(views, Some(metadata))?)
}

/// The I3D pickle (`i3d-kinetics-400.ckpt`) -> tensors named `params.Conv3d_1a_7x7.Conv_0.kernel`,
/// `batch_stats.Mixed_3b.Branch_0.Conv3d_0a_1x1.BatchNorm_0.mean`, ...
pub(crate) fn i3d_from_pickle(bytes: &[u8]) -> Result<Vec<(String, RawTensor)>> {
    let root = pickle::load(bytes).context("reading the I3D checkpoint pickle")?;
    let mut arrays = vec![];
    pickle::flatten_arrays(root, "", &mut arrays)?;
    let mut out = Vec::with_capacity(arrays.len());
    for (name, a) in arrays {
        // flax names submodules `Branch_0/Conv3d_0a_1x1`, `Logits/Conv3d_0c_1x1`: one separator.
        let name = name.replace('/', ".");
        let values = a.to_f32().with_context(|| format!("I3D tensor {name}"))?;
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        out.push((name, RawTensor { dtype: Dtype::F32, shape: a.shape.clone(), data }));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// The TorchScript Inception (`default_1.pt`) -> tensors named `layers.mixed_4.tower.conv_1.weight`
/// (and `.beta`, `.mean`, `.var`), plus each conv's `stride` ([1], i64) and `padding` ([2], i64,
/// (pad_h, pad_w)) read from the module attributes.
pub(crate) fn inception_from_torchscript(bytes: &[u8]) -> Result<Vec<(String, RawTensor)>> {
    let mut zip = zip::ZipArchive::new(Cursor::new(bytes)).context("opening the TorchScript zip")?;
    let names = zip.file_names().map(|n| n.map(|n| n.into_owned())).collect::<std::result::Result<Vec<String>, _>>()?;
    let pkl_name = names
        .into_iter()
        .find(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1)
        .context("no <root>/data.pkl in the TorchScript archive")?;
    let root_dir = pkl_name.trim_end_matches("data.pkl").to_string();
    let mut pkl = vec![];
    zip.by_name(&pkl_name)?.read_to_end(&mut pkl)?;
    let mut stack = Stack::empty();
    stack.read_loop(&mut Cursor::new(&pkl)).map_err(|e| anyhow::anyhow!("reading {pkl_name}: {e}"))?;
    let obj = stack.finalize().map_err(|e| anyhow::anyhow!("reading {pkl_name}: {e}"))?;

    let mut found = vec![];
    walk_module(obj, "", &mut found)?;
    let mut out = vec![];
    for (name, item) in found {
        // `net.layers.conv.weight` -> `layers.conv.weight`: drop the wrapper module.
        let name = name.strip_prefix("net.").unwrap_or(&name).to_string();
        let t = match item {
            Item::Tensor(t) => {
                let mut data = vec![];
                zip.by_name(&format!("{root_dir}data/{}", t.storage))
                    .with_context(|| format!("storage {} of {name}", t.storage))?
                    .read_to_end(&mut data)?;
                tensor_from_storage(&name, &t, &data)?
            }
            Item::Ints(v) => RawTensor::i64s(&v),
        };
        out.push((name, t));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

struct TensorRef {
    storage: String,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

enum Item {
    Tensor(TensorRef),
    /// `stride` (one int) or `padding` (one int, or a list of two).
    Ints(Vec<i64>),
}

fn walk_module(obj: Object, prefix: &str, out: &mut Vec<(String, Item)>) -> Result<()> {
    let join = |k: &str| if prefix.is_empty() { k.to_string() } else { format!("{prefix}.{k}") };
    match obj {
        // A scripted module: NEWOBJ of a `__torch__.*` class, then BUILD with its state dict.
        Object::Build { callable, args } => {
            let Object::Dict(items) = *args else { bail!("module '{prefix}' state is not a dict") };
            let is_module = matches!(&*callable, Object::Reduce { callable, .. }
                if matches!(&**callable, Object::Class { module_name, .. } if module_name.starts_with("__torch__")));
            if !is_module {
                bail!("unexpected object at '{prefix}': {callable:?}")
            }
            for (k, v) in items {
                let Object::Unicode(k) = k else { continue };
                match k.as_str() {
                    "training" | "_is_full_backward_hook" => {}
                    "stride" => out.push((join(&k), Item::Ints(ints(&v, 1)?))),
                    "padding" => out.push((join(&k), Item::Ints(ints(&v, 2)?))),
                    _ => walk_module(v, &join(&k), out)?,
                }
            }
            Ok(())
        }
        Object::Reduce { callable, args } if is_class(&callable, "torch._utils", "_rebuild_tensor_v2") => {
            out.push((
                prefix.to_string(),
                Item::Tensor(tensor_ref(*args).with_context(|| format!("tensor {prefix}"))?),
            ));
            Ok(())
        }
        other => bail!("unexpected value at '{prefix}': {other:?}"),
    }
}

fn is_class(o: &Object, module: &str, class: &str) -> bool {
    matches!(o, Object::Class { module_name, class_name } if module_name == module && class_name == class)
}

fn int(o: &Object) -> Result<i64> {
    match o {
        Object::Int(v) => Ok(*v as i64),
        Object::Long(v) => Ok(*v),
        other => bail!("expected an int, got {other:?}"),
    }
}

/// An int attribute (repeated `n` times) or a `build_intlist([..])` list attribute.
fn ints(o: &Object, n: usize) -> Result<Vec<i64>> {
    match o {
        Object::Int(_) | Object::Long(_) => Ok(vec![int(o)?; n]),
        Object::List(v) | Object::Tuple(v) => v.iter().map(int).collect(),
        Object::Reduce { callable, args } if is_class(callable, "torch.jit._pickle", "build_intlist") => {
            match &**args {
                Object::Tuple(a) if a.len() == 1 => ints(&a[0], n),
                other => bail!("bad build_intlist args {other:?}"),
            }
        }
        other => bail!("expected an int or int list, got {other:?}"),
    }
}

/// `_rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)` where storage is
/// `persistent_load(('storage', torch.FloatStorage, key, location, numel))`.
fn tensor_ref(args: Object) -> Result<TensorRef> {
    let Object::Tuple(a) = args else { bail!("rebuild args are not a tuple") };
    if a.len() < 4 {
        bail!("rebuild args have {} items", a.len())
    }
    let Object::PersistentLoad(pid) = &a[0] else { bail!("tensor storage is not a persistent id") };
    let Object::Tuple(pid) = &**pid else { bail!("storage id is not a tuple") };
    if pid.len() < 3 || !is_class(&pid[1], "torch", "FloatStorage") {
        bail!("only float32 storages are supported, got {pid:?}")
    }
    let Object::Unicode(storage) = &pid[2] else { bail!("storage key is not a string") };
    let dims = |o: &Object| -> Result<Vec<usize>> {
        match o {
            Object::Tuple(v) => v.iter().map(|x| Ok(int(x)? as usize)).collect(),
            other => bail!("expected a tuple of dims, got {other:?}"),
        }
    };
    Ok(TensorRef { storage: storage.clone(), offset: int(&a[1])? as usize, size: dims(&a[2])?, stride: dims(&a[3])? })
}

/// Copies a (contiguous) float32 tensor out of its storage bytes.
fn tensor_from_storage(name: &str, t: &TensorRef, storage: &[u8]) -> Result<RawTensor> {
    let n: usize = t.size.iter().product();
    let mut expect = 1;
    for (d, s) in t.size.iter().zip(&t.stride).rev() {
        if *d > 1 && *s != expect {
            bail!("tensor {name} {:?} has non-contiguous strides {:?}", t.size, t.stride)
        }
        expect *= d;
    }
    let (start, end) = (4 * t.offset, 4 * (t.offset + n));
    if end > storage.len() {
        bail!("tensor {name} {:?} runs past its storage ({} bytes)", t.size, storage.len())
    }
    Ok(RawTensor { dtype: Dtype::F32, shape: t.size.clone(), data: storage[start..end].to_vec() })
}
