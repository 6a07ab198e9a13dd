//! Weight quantization at load (`--quant q8_0|q4k`): the decoder's projections and the LM head are
//! converted from the checkpoint's floats to GGML blocks as each layer is built (so the float copy
//! of the whole decoder is never resident). On the CPU the activations are quantized to 8 bits
//! once per product and each output is a block dot product on rayon's threads: q8_0 with this
//! project's AVX-512BW kernel (`model::q8`), q4k in GGML's numbers repacked for this
//! project's AVX-512BW kernel (`model::q4k`; portable fallbacks for both); other
//! devices use candle's quantized matmul.
//!
//! The towers, the embedding and the norms stay in floats: they are a small share of the bytes
//! and of the decode time, and the embedding is a row lookup.

use std::fmt;
use std::str::FromStr;

use candle_core::quantized::GgmlDType;

/// A weight format for the decoder's matrices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quant {
    /// 8-bit weights, one scale per 32 (f32 here, f16 in GGML: 9 / 8.5 bits per weight).
    Q8_0,
    /// 4-bit k-quants, super-blocks of 256 with 6-bit scales (4.5 bits per weight in GGML; 4.75
    /// on the CPU here, the scales and mins unpacked to a byte each).
    Q4K,
}

impl Quant {
    pub const ALL: [Quant; 2] = [Quant::Q8_0, Quant::Q4K];

    pub fn ggml(self) -> GgmlDType {
        match self {
            Quant::Q8_0 => GgmlDType::Q8_0,
            Quant::Q4K => GgmlDType::Q4K,
        }
    }

    /// Weights per block: a matrix whose input width is not a multiple stays in floats.
    pub fn block_size(self) -> usize {
        self.ggml().block_size()
    }

    pub fn name(self) -> &'static str {
        match self {
            Quant::Q8_0 => "q8_0",
            Quant::Q4K => "q4k",
        }
    }
}

impl fmt::Display for Quant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown weight quantization {0:?} (use q8_0 or q4k)")]
pub struct UnknownQuant(pub String);

impl FromStr for Quant {
    type Err = UnknownQuant;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "q8_0" | "q8" => Ok(Quant::Q8_0),
            "q4k" | "q4_k" | "q4_k_m" => Ok(Quant::Q4K),
            _ => Err(UnknownQuant(s.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_ones_are_refused() {
        for q in Quant::ALL {
            assert_eq!(q.name().parse::<Quant>(), Ok(q));
        }
        assert_eq!("Q4_K".parse::<Quant>(), Ok(Quant::Q4K));
        assert!("q3k".parse::<Quant>().is_err());
        assert_eq!(Quant::Q8_0.block_size(), 32);
        assert_eq!(Quant::Q4K.block_size(), 256);
    }
}
