//! What a head file says about itself: the trainer records its objective and how a cIMLE head's
//! output is read in the safetensors metadata, and loading checks it against the config.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result};

use crate::model::CimleOutput;

/// safetensors metadata keys a head file written by the trainer carries.
pub const META_OBJECTIVE: &str = "imle_vla.objective";
/// How a cimle head's output is read (`direct` or `residual`): a head trained one way and served
/// the other produces wrong actions with no error, so the file says which it is.
pub const META_CIMLE_OUTPUT: &str = "imle_vla.cimle_output";

/// The `__metadata__` of a safetensors file (empty when it has none), read from the header only.
pub fn file_metadata(path: &Path) -> Result<HashMap<String, String>> {
    use std::io::Read;
    let mut f =
        std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut n = [0u8; 8];
    f.read_exact(&mut n)?;
    let n = u64::from_le_bytes(n);
    // safetensors caps the header at 100 MB; a larger length is not a safetensors file.
    if n > 100_000_000 {
        anyhow::bail!("{} is not a safetensors file", path.display());
    }
    let mut h = vec![0u8; n as usize];
    f.read_exact(&mut h)?;
    let v: serde_json::Value = serde_json::from_slice(&h)
        .with_context(|| format!("{}: unreadable safetensors header", path.display()))?;
    Ok(v.get("__metadata__")
        .and_then(|m| m.as_object())
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string())))
                .collect()
        })
        .unwrap_or_default())
}

/// The output mode a trained cimle head file records (`None`: not recorded, e.g. a head from
/// before this field or from another tool).
pub fn head_output(path: &Path) -> Result<Option<CimleOutput>> {
    file_metadata(path)?
        .get(META_CIMLE_OUTPUT)
        .map(|s| {
            s.parse()
                .map_err(|e: String| anyhow::anyhow!("{}: {e}", path.display()))
        })
        .transpose()
}
