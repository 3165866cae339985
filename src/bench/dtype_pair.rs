//! Two compute dtypes of one model timed against each other (`bench --dtype f32,bf16`): the
//! same random weights built twice, each part run alternately so that neither dtype gets the
//! warmer caches or the quieter moment of a shared machine.

use anyhow::Result;
use candle_core::{DType, Tensor};

use super::engine::{time_pair, BatchInputs, BenchModel, BenchOptions};
use crate::model::ActionHead;

/// Print, per batch and part, both medians and the second dtype's speed-up over the first, and
/// how far the two dtypes' actions are apart for the same inputs and noise.
pub(super) fn compare(a: &BenchModel, b: &BenchModel, opts: &BenchOptions) -> Result<()> {
    let cfg = a.backbone.config().clone();
    let dev = a.backbone.device().clone();
    let (na, nb) = (a.precision.name(), b.precision.name());
    for &batch in &opts.batches {
        let x = BatchInputs::new(&cfg, batch, opts, &dev)?;
        let inp = x.prefix();
        let noise_a = x.noise.to_dtype(a.backbone.dtype())?;
        let noise_b = x.noise.to_dtype(b.backbone.dtype())?;
        let mut lines = Vec::new();
        let (ta, tb) = time_pair(
            opts,
            || {
                a.backbone.prefix(&inp, false)?;
                Ok(())
            },
            || {
                b.backbone.prefix(&inp, false)?;
                Ok(())
            },
        )?;
        lines.push(("backbone", ta.0, tb.0));
        let ctx_a = a
            .flow
            .expert()
            .suffix_context(&a.backbone.prefix(&inp, false)?.cache, 1)?;
        let ctx_b = b
            .flow
            .expert()
            .suffix_context(&b.backbone.prefix(&inp, false)?.cache, 1)?;
        let (cond_a, cond_b) = (
            a.flow.expert().condition(&[1.0])?,
            b.flow.expert().condition(&[1.0])?,
        );
        let (ta, tb) = time_pair(
            opts,
            || {
                a.flow.expert().velocity(&ctx_a, &noise_a, &cond_a)?;
                Ok(())
            },
            || {
                b.flow.expert().velocity(&ctx_b, &noise_b, &cond_b)?;
                Ok(())
            },
        )?;
        lines.push(("expert_step", ta.0, tb.0));
        let mut diffs = Vec::new();
        for (name, ha, hb) in [
            (
                "flow10",
                &a.flow as &dyn ActionHead,
                &b.flow as &dyn ActionHead,
            ),
            (
                "cimle",
                &a.cimle as &dyn ActionHead,
                &b.cimle as &dyn ActionHead,
            ),
        ] {
            // As the engine runs a request: one prefix pass, then the head over the cache.
            let run = |m: &BenchModel, h: &dyn ActionHead, noise: &Tensor| -> Result<Tensor> {
                let cache = m.backbone.prefix(&inp, false)?.cache;
                let c = h.expert().suffix_context(&cache, 1)?;
                Ok(h.sample(&c, noise, None)?.to_dtype(DType::F32)?)
            };
            let (ta, tb) = time_pair(
                opts,
                || {
                    run(a, ha, &noise_a)?.flatten_all()?.to_vec1::<f32>()?;
                    Ok(())
                },
                || {
                    run(b, hb, &noise_b)?.flatten_all()?.to_vec1::<f32>()?;
                    Ok(())
                },
            )?;
            lines.push((name, ta.0, tb.0));
            let d = (run(a, ha, &noise_a)? - run(b, hb, &noise_b)?)?
                .abs()?
                .flatten_all()?
                .max(0)?
                .to_scalar::<f32>()?;
            diffs.push((name, d));
        }
        for (part, ma, mb) in lines {
            println!(
                "bench config={} batch={batch} dtypes={na}_vs_{nb} part={part} {na}_ms={:.3} {nb}_ms={:.3} speedup_{nb}={:.3}",
                a.name,
                ma * 1e3,
                mb * 1e3,
                ma / mb
            );
        }
        for (head, d) in diffs {
            println!(
                "bench config={} batch={batch} dtypes={na}_vs_{nb} head={head} max_abs_action_diff={d:.3e}",
                a.name
            );
        }
    }
    Ok(())
}
