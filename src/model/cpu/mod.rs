//! CPU kernels behind candle ops: softmax, RMS normalisation and GELU as custom ops
//! ([`kernels`]), and the fused attention for small heads ([`fused_attention`]). The model calls
//! them like any candle op; which attention runs is chosen when a model is built
//! ([`crate::model::attention::AttentionKernel`]), not by a process-wide switch.

pub mod fused_attention;
pub mod kernels;
