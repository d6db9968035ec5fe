//! Saving, loading, counting and broadcasting a `VarStore`'s variables.
//!
//! # Weights blob (format version 1)
//!
//! One contiguous little-endian buffer, for broadcasting weights from the learner to the actors:
//!
//! | bytes | content |
//! |---|---|
//! | 4 | magic `PSKW` |
//! | 4 | format version (u32, = [`BLOB_VERSION`]) |
//! | 4 | shape checksum (u32): CRC-32 of `name:dim0,dim1,…;` over all variables in name order |
//! | 4 | number of variables (u32) |
//! | 8 | number of f32 values that follow (u64) |
//! | 4·N | the f32 values of every variable (trainable and buffers), in name order, row-major |
//!
//! Import checks magic, version, checksum and length, then copies in place (no reallocation), so
//! the same `VarStore` keeps serving forward passes.

use std::path::Path;

use tch::{Device, Kind, Tensor, nn::VarStore};

use crate::NetError;

/// Version of the weights blob format.
pub const BLOB_VERSION: u32 = 1;
const MAGIC: &[u8; 4] = b"PSKW";
const HEADER: usize = 24;

/// Parameter and memory counts of a `VarStore`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ParamCount {
    /// Elements of trainable variables (the paper's "Params").
    pub params: u64,
    /// Elements of all variables, buffers included (batch-norm statistics, spectral-norm vectors).
    pub elements: u64,
    /// Bytes of all variables.
    pub bytes: u64,
}

impl ParamCount {
    /// Size of all variables in MiB.
    pub fn mib(&self) -> f64 {
        self.bytes as f64 / (1024.0 * 1024.0)
    }
}

/// Counts the variables of `vs`.
pub fn param_count(vs: &VarStore) -> ParamCount {
    let params = vs.trainable_variables().iter().map(|t| t.numel() as u64).sum();
    let vars = vs.variables();
    let elements = vars.values().map(|t| t.numel() as u64).sum();
    let bytes = vars.values().map(|t| t.numel() as u64 * t.kind().elt_size_in_bytes() as u64).sum();
    ParamCount { params, elements, bytes }
}

fn sorted(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The shape checksum of `vs` (CRC-32 of names and shapes in name order).
pub fn shape_checksum(vs: &VarStore) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for (name, t) in sorted(vs) {
        let dims: Vec<String> = t.size().iter().map(|d| d.to_string()).collect();
        h.update(format!("{name}:{};", dims.join(",")).as_bytes());
    }
    h.finalize()
}

/// Exports every variable of `vs` into one blob (see the module docs).
pub fn export_blob(vs: &VarStore) -> Result<Vec<u8>, NetError> {
    let vars = sorted(vs);
    let total: usize = vars.iter().map(|(_, t)| t.numel()).sum();
    let mut out = Vec::with_capacity(HEADER + 4 * total);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&BLOB_VERSION.to_le_bytes());
    out.extend_from_slice(&shape_checksum(vs).to_le_bytes());
    out.extend_from_slice(&(vars.len() as u32).to_le_bytes());
    out.extend_from_slice(&(total as u64).to_le_bytes());
    for (_, t) in &vars {
        let flat = t.f_detach()?.f_to_device(Device::Cpu)?.f_to_kind(Kind::Float)?.f_contiguous()?.f_reshape([-1])?;
        let v = Vec::<f32>::try_from(&flat)?;
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    Ok(out)
}

/// The header fields of a blob: `(version, shape checksum, variables, values)`.
pub fn blob_header(blob: &[u8]) -> Result<(u32, u32, u32, u64), NetError> {
    if blob.len() < HEADER || &blob[0..4] != MAGIC {
        return Err(NetError::Blob("not a pointseek weights blob".into()));
    }
    let u32_at = |i: usize| u32::from_le_bytes(blob[i..i + 4].try_into().expect("4 bytes"));
    let total = u64::from_le_bytes(blob[16..24].try_into().expect("8 bytes"));
    Ok((u32_at(4), u32_at(8), u32_at(12), total))
}

/// Imports a blob made by [`export_blob`] into `vs`, which must have the same variables and shapes.
pub fn import_blob(vs: &VarStore, blob: &[u8]) -> Result<(), NetError> {
    let (version, checksum, count, total) = blob_header(blob)?;
    if version != BLOB_VERSION {
        return Err(NetError::Blob(format!("blob format version {version}, this build reads {BLOB_VERSION}")));
    }
    let vars = sorted(vs);
    let want = shape_checksum(vs);
    if checksum != want || count as usize != vars.len() {
        return Err(NetError::Blob(format!(
            "blob shape checksum {checksum:08x} ({count} variables) does not match the network's {want:08x} ({} variables)",
            vars.len()
        )));
    }
    let need: usize = vars.iter().map(|(_, t)| t.numel()).sum();
    if total as usize != need || blob.len() != HEADER + 4 * need {
        return Err(NetError::Blob(format!(
            "blob holds {total} values in {} bytes, the network needs {need}",
            blob.len()
        )));
    }
    let mut off = HEADER;
    tch::no_grad(|| -> Result<(), NetError> {
        for (_, t) in vars {
            let n = t.numel();
            let vals: Vec<f32> = blob[off..off + 4 * n]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect();
            off += 4 * n;
            let src = Tensor::f_from_slice(&vals)?.f_reshape(t.size())?.f_to_device(t.device())?.f_to_kind(t.kind())?;
            t.shallow_clone().f_copy_(&src)?;
        }
        Ok(())
    })
}

/// Saves every variable of `vs` as safetensors.
pub fn save_safetensors(vs: &VarStore, path: impl AsRef<Path>) -> Result<(), NetError> {
    let path = path.as_ref();
    if path.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return Err(NetError::Io(format!("{}: the file name must end in .safetensors", path.display())));
    }
    Ok(vs.save(path)?)
}

/// Loads a safetensors file into `vs` (every variable must be present with its shape).
pub fn load_safetensors(vs: &mut VarStore, path: impl AsRef<Path>) -> Result<(), NetError> {
    let path = path.as_ref();
    if path.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return Err(NetError::Io(format!("{}: the file name must end in .safetensors", path.display())));
    }
    Ok(vs.load(path)?)
}
