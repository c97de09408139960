//! Weight files: safetensors with the model's identity (arch, profile) in the
//! metadata, loaded strictly so a wrong file fails with the first tensor that
//! does not fit instead of silently keeping random weights.

use crate::error::{PerceptionError, Result, io_at};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Writes every variable of `vars` (sorted by name) plus `extra` tensors as f32,
/// with `metadata` in the header.
pub fn save(
    vars: &VarMap,
    extra: &BTreeMap<String, Tensor>,
    metadata: &BTreeMap<String, String>,
    path: &Path,
) -> Result<()> {
    let data = vars.data().lock().expect("var map lock");
    let mut tensors: BTreeMap<String, (Vec<usize>, Vec<u8>)> = BTreeMap::new();
    let mut put = |name: &str, t: &Tensor| -> Result<()> {
        let v: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        tensors.insert(name.to_string(), (t.dims().to_vec(), bytes));
        Ok(())
    };
    for (name, var) in data.iter() {
        put(name, var.as_tensor())?;
    }
    for (name, t) in extra {
        put(name, t)?;
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(n, (shape, bytes))| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .expect("shape and byte length agree by construction");
            (n.clone(), view)
        })
        .collect();
    let meta: HashMap<String, String> = metadata.clone().into_iter().collect();
    let bytes = safetensors::tensor::serialize(views, Some(meta)).map_err(|e| PerceptionError::WeightsFormat {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io_at(dir))?;
    }
    // Write then rename, so an interrupted save never leaves a torn file.
    let tmp = path.with_extension("safetensors.tmp");
    std::fs::write(&tmp, bytes).map_err(io_at(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_at(path))
}

/// A weight file read into memory: tensors by name and the header metadata.
pub struct WeightFile {
    pub tensors: HashMap<String, Tensor>,
    pub metadata: BTreeMap<String, String>,
}

/// The largest weight file read (the shipped ones are 1-3 MB; the paper
/// profile's are larger).
pub const MAX_WEIGHT_BYTES: u64 = 1 << 30;

/// The header metadata of the weight file whose bytes are `bytes` (read from
/// `path`, named in an error), without decoding its tensors.
pub fn metadata_of(bytes: &[u8], path: &Path) -> Result<BTreeMap<String, String>> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| PerceptionError::WeightsFormat {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(header.metadata().clone().unwrap_or_default().into_iter().collect())
}

/// Reads a weight file.
pub fn read(path: &Path) -> Result<WeightFile> {
    let bytes = sim::files::read_bounded(path, MAX_WEIGHT_BYTES).map_err(io_at(path))?;
    let format = |reason: String| PerceptionError::WeightsFormat {
        path: path.to_path_buf(),
        reason,
    };
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| format(e.to_string()))?;
    let metadata = metadata_of(&bytes, path)?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(format(format!("tensor `{name}` is {:?}, expected F32", view.dtype())));
        }
        let t = Tensor::from_raw_buffer(view.data(), DType::F32, view.shape(), &Device::Cpu)?;
        tensors.insert(name, t);
    }
    Ok(WeightFile { tensors, metadata })
}

/// Fills every variable of `vars` from `file`; checks the metadata keys in
/// `expect` (e.g. arch, profile) first. Tensors are checked in name order,
/// so the error names the first one that is missing or has the wrong shape.
pub fn load_into(vars: &VarMap, file: &WeightFile, path: &Path, expect: &[(&'static str, &str)]) -> Result<()> {
    check_metadata(file, path, expect)?;
    let data = vars.data().lock().expect("var map lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        set_var(&data[name], file, path, name)?;
    }
    Ok(())
}

/// What [`check_metadata`] reads for a field the file lacks; expecting it
/// asks for the field to be absent.
pub const ABSENT_METADATA: &str = "(none)";

/// Checks that the file's metadata carries each `(field, value)` of `expect`.
pub fn check_metadata(file: &WeightFile, path: &Path, expect: &[(&'static str, &str)]) -> Result<()> {
    for &(field, want) in expect {
        let found = file.metadata.get(field).map(String::as_str).unwrap_or(ABSENT_METADATA);
        if found != want {
            return Err(PerceptionError::WeightsMismatch {
                path: path.to_path_buf(),
                field,
                expected: want.to_string(),
                found: found.to_string(),
            });
        }
    }
    Ok(())
}

/// Sets `var` to the file's tensor `name`, naming it when it is missing or
/// its shape differs.
pub fn set_var(var: &candle_core::Var, file: &WeightFile, path: &Path, name: &str) -> Result<()> {
    let t = file.tensors.get(name).ok_or_else(|| PerceptionError::WeightsMissing {
        path: path.to_path_buf(),
        tensor: name.to_string(),
    })?;
    if t.dims() != var.dims() {
        return Err(PerceptionError::WeightsShape {
            path: path.to_path_buf(),
            tensor: name.to_string(),
            expected: var.dims().to_vec(),
            found: t.dims().to_vec(),
        });
    }
    var.set(t)?;
    Ok(())
}
