//! The built-in default model: the trained miniature (`imle-vla mini-task reproduce
//! --default-model assets/default-model`: a pi0.5-architecture backbone with its flow head and
//! the cIMLE m = 2 head, robot preset `point2d`), compiled into the binary so `imle-vla serve`
//! works with no flags from any directory, in a container as on a laptop.

use std::path::Path;

use anyhow::{Context, Result};

/// Every file of the checkpoint directory, as shipped in `assets/default-model`.
const FILES: [(&str, &[u8]); 6] = [
    (
        "config.json",
        include_bytes!("../../assets/default-model/config.json"),
    ),
    (
        "model.safetensors",
        include_bytes!("../../assets/default-model/model.safetensors"),
    ),
    (
        "flow.safetensors",
        include_bytes!("../../assets/default-model/flow.safetensors"),
    ),
    (
        "cimle_m2.safetensors",
        include_bytes!("../../assets/default-model/cimle_m2.safetensors"),
    ),
    (
        "tokenizer.json",
        include_bytes!("../../assets/default-model/tokenizer.json"),
    ),
    (
        "norm_stats.json",
        include_bytes!("../../assets/default-model/norm_stats.json"),
    ),
];

/// A short fingerprint of the embedded files (FNV-1a 64), so a cached copy written by an
/// older build is never mistaken for this one.
pub fn fingerprint() -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for (name, bytes) in FILES {
        for b in name.as_bytes().iter().chain(bytes.iter()) {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    format!("{h:016x}")
}

/// Write the built-in model's checkpoint directory to `dir`.
pub fn write_builtin_model(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for (name, bytes) in FILES {
        let path = dir.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{Engine, EngineOptions};

    #[test]
    fn the_written_copy_loads_as_the_trained_miniature() {
        let dir = tempfile::tempdir().unwrap();
        write_builtin_model(dir.path()).unwrap();
        let e = Engine::load(
            dir.path(),
            EngineOptions {
                force_cpu: true,
                ..Default::default()
            },
        )
        .unwrap();
        let m = e.metadata();
        assert_eq!(m.model_id, "imle-vla-mini-point2d");
        assert_eq!((m.horizon, m.action_dim), (16, 2));
        assert_ne!(fingerprint(), "cbf29ce484222325", "nothing was hashed");
    }
}
