//! Resampling to the feature extractor's rate (16 kHz), streaming-capable.
//!
//! The reference pipeline loads audio with `librosa.load(path, sr=16000)`, which resamples with soxr's
//! "HQ" recipe and then pads/trims to `ceil(n · to / from)` samples (`librosa.resample`, `fix_length`).
//! rubato's `SincFixedIn` does the polyphase work here, driven by a Kaiser-windowed sinc whose
//! response was fitted to soxr-HQ (measured with sines on 8–96 kHz inputs, see `SOXR_*`): flat to
//! 0.925 of the lower Nyquist, −6.4 dB at 0.9575, below −140 dB at 1.0, zero delay. The kernel is
//! placed so that output `k` is the band-limited signal at input time `k · from / to` exactly, as
//! soxr's linear-phase output is.
//!
//! Streaming and whole-clip resampling are the same code path: [`StreamResampler`] consumes input in
//! fixed internal blocks, so the output does not depend on how the input was split into pushes.

use rubato::sinc_interpolator::SincInterpolator;
use rubato::{Resampler as _, SincFixedIn, SincInterpolationType};

/// Cut-off of the fitted kernel, relative to the Nyquist frequency of the lower of the two rates.
const SOXR_CUTOFF: f64 = 0.956_85;
/// Half-width of the kernel's Kaiser window, in samples at the lower of the two rates.
const SOXR_HALF_WIDTH: f64 = 101.695;
/// Kaiser window shape (≈ 140 dB stop band).
const SOXR_BETA: f64 = 13.707;
/// Input samples per `SincFixedIn::process` call.
const BLOCK: usize = 1024;
/// Above this many table entries (`phases · taps`) the kernel table is sampled at [`CUBIC_PHASES`] and
/// interpolated, instead of holding one exact phase per output position.
const MAX_EXACT_TABLE: usize = 4 << 20;
const CUBIC_PHASES: usize = 512;

#[derive(Debug, thiserror::Error)]
pub enum ResampleError {
    #[error("cannot resample {from_hz} Hz to {to_hz} Hz: a rate is zero")]
    ZeroRate { from_hz: u32, to_hz: u32 },
    #[error("cannot build a {from_hz} Hz → {to_hz} Hz resampler: {source}")]
    Construction {
        from_hz: u32,
        to_hz: u32,
        #[source]
        source: rubato::ResamplerConstructionError,
    },
    #[error("resampling {from_hz} Hz → {to_hz} Hz failed: {source}")]
    Process {
        from_hz: u32,
        to_hz: u32,
        #[source]
        source: rubato::ResampleError,
    },
}

/// Resamples a whole clip (mono) from `from_hz` to `to_hz`; a copy when the rates are equal.
pub fn resample(samples: &[f32], from_hz: u32, to_hz: u32) -> Result<Vec<f32>, ResampleError> {
    let mut resampler = StreamResampler::new(from_hz, to_hz)?;
    let mut out = Vec::with_capacity(output_len(samples.len() as u64, from_hz, to_hz) as usize);
    resampler.push(samples, &mut out)?;
    resampler.finish(&mut out)?;
    Ok(out)
}

/// Output length for `n` input samples: `ceil(n · to / from)`, as librosa's `fix_length` makes it.
pub fn output_len(n: u64, from_hz: u32, to_hz: u32) -> u64 {
    (n * to_hz as u64).div_ceil(from_hz as u64)
}

/// Samples that soxr itself computes: `n · to / from` rounded half up; librosa pads the rest with zeros.
fn soxr_len(n: u64, from_hz: u32, to_hz: u32) -> u64 {
    (2 * n * to_hz as u64 + from_hz as u64) / (2 * from_hz as u64)
}

/// A resampler fed in pieces: `push` returns what is ready, `finish` the filter tail.
pub struct StreamResampler {
    from_hz: u32,
    to_hz: u32,
    sinc: Option<Box<SincState>>,
    consumed: u64,
    produced: u64,
}

struct SincState {
    inner: SincFixedIn<f32>,
    pending: Vec<f32>,
    scratch: Vec<f32>,
}

impl StreamResampler {
    pub fn new(from_hz: u32, to_hz: u32) -> Result<Self, ResampleError> {
        if from_hz == 0 || to_hz == 0 {
            return Err(ResampleError::ZeroRate { from_hz, to_hz });
        }
        let sinc = if from_hz == to_hz {
            None
        } else {
            let ratio = to_hz as f64 / from_hz as f64;
            let (kernel, interpolation) = KaiserSinc::new(from_hz, to_hz);
            let inner = SincFixedIn::new_with_interpolator(
                ratio,
                1.0,
                interpolation,
                Box::new(kernel),
                BLOCK,
                1,
            )
            .map_err(|source| ResampleError::Construction {
                from_hz,
                to_hz,
                source,
            })?;
            let scratch = vec![0.0; inner.output_frames_max()];
            Some(Box::new(SincState {
                inner,
                pending: Vec::with_capacity(BLOCK),
                scratch,
            }))
        };
        Ok(Self {
            from_hz,
            to_hz,
            sinc,
            consumed: 0,
            produced: 0,
        })
    }

    pub fn from_hz(&self) -> u32 {
        self.from_hz
    }

    pub fn to_hz(&self) -> u32 {
        self.to_hz
    }

    /// Appends to `out` every output sample whose inputs have all arrived.
    pub fn push(&mut self, input: &[f32], out: &mut Vec<f32>) -> Result<(), ResampleError> {
        self.consumed += input.len() as u64;
        let Some(state) = self.sinc.as_mut() else {
            out.extend_from_slice(input);
            self.produced += input.len() as u64;
            return Ok(());
        };
        let mut rest = input;
        while !rest.is_empty() {
            let take = (BLOCK - state.pending.len()).min(rest.len());
            state.pending.extend_from_slice(&rest[..take]);
            rest = &rest[take..];
            if state.pending.len() == BLOCK {
                let n = state.process(self.from_hz, self.to_hz)?;
                out.extend_from_slice(&state.scratch[..n]);
                self.produced += n as u64;
                state.pending.clear();
            }
        }
        Ok(())
    }

    /// Flushes the filter: after this, exactly [`output_len`] samples have been emitted in total.
    /// The resampler then starts over as if new.
    pub fn finish(&mut self, out: &mut Vec<f32>) -> Result<(), ResampleError> {
        let computed = soxr_len(self.consumed, self.from_hz, self.to_hz);
        let total = output_len(self.consumed, self.from_hz, self.to_hz);
        if let Some(state) = self.sinc.as_mut() {
            // Zero blocks past the end give the filter tail, as soxr's flush does.
            while self.produced < computed {
                state.pending.resize(BLOCK, 0.0);
                let n = state.process(self.from_hz, self.to_hz)?;
                let keep = (computed - self.produced).min(n as u64) as usize;
                out.extend_from_slice(&state.scratch[..keep]);
                self.produced += keep as u64;
                state.pending.clear();
            }
            state.inner.reset();
            state.pending.clear();
        }
        // librosa's fix_length pads soxr's rounded length up to the ceiling with zeros.
        out.resize(out.len() + (total - self.produced) as usize, 0.0);
        self.consumed = 0;
        self.produced = 0;
        Ok(())
    }
}

impl SincState {
    fn process(&mut self, from_hz: u32, to_hz: u32) -> Result<usize, ResampleError> {
        let (_, n) = self
            .inner
            .process_into_buffer(&[&self.pending], &mut [&mut self.scratch], None)
            .map_err(|source| ResampleError::Process {
                from_hz,
                to_hz,
                source,
            })?;
        Ok(n)
    }
}

/// The soxr-HQ-like kernel as a rubato interpolator: `phases` copies of the kernel, each shifted by
/// `1 / phases` input samples.
struct KaiserSinc {
    table: Vec<Vec<f32>>,
    taps: usize,
}

impl KaiserSinc {
    fn new(from_hz: u32, to_hz: u32) -> (Self, SincInterpolationType) {
        let lower = from_hz.min(to_hz) as f64;
        // Everything below is in input samples.
        let scale = lower / from_hz as f64;
        let cutoff = SOXR_CUTOFF * scale;
        let half_width = SOXR_HALF_WIDTH / scale;
        let step = from_hz as f64 / to_hz as f64;
        // rubato evaluates output k at window start floor(idx) with idx = k·step + step − taps/2,
        // and its window covers `taps` input samples from there: shift the kernel centre by
        // taps/2 − step so that output k lands on input time k·step, with room for the support.
        let taps = (2.0 * (half_width + step) + 4.0).ceil() as usize;
        let taps = taps.div_ceil(8) * 8;
        let offset = taps as f64 / 2.0 - step;
        let exact_phases = (to_hz / gcd(from_hz, to_hz)) as usize;
        let (phases, interpolation) = if exact_phases * taps <= MAX_EXACT_TABLE {
            (exact_phases, SincInterpolationType::Nearest)
        } else {
            (CUBIC_PHASES, SincInterpolationType::Cubic)
        };
        let i0_beta = bessel_i0(SOXR_BETA);
        let kernel = |t: f64| -> f64 {
            let u = t / half_width;
            if u.abs() >= 1.0 {
                return 0.0;
            }
            let window = bessel_i0(SOXR_BETA * (1.0 - u * u).sqrt()) / i0_beta;
            cutoff * sinc(cutoff * t) * window
        };
        let mut table: Vec<Vec<f64>> = (0..phases)
            .map(|s| {
                let shift = s as f64 / phases as f64 + offset;
                (0..taps).map(|p| kernel(p as f64 - shift)).collect()
            })
            .collect();
        // Unit DC gain on average over the phases (the kernel's integral), as rubato's make_sincs.
        let sum: f64 = table.iter().flatten().sum::<f64>() / phases as f64;
        for row in &mut table {
            row.iter_mut().for_each(|v| *v /= sum);
        }
        let table = table
            .into_iter()
            .map(|row| row.into_iter().map(|v| v as f32).collect())
            .collect();
        (Self { table, taps }, interpolation)
    }
}

impl SincInterpolator<f32> for KaiserSinc {
    fn get_sinc_interpolated(&self, wave: &[f32], index: usize, subindex: usize) -> f32 {
        dot(&wave[index..index + self.taps], &self.table[subindex])
    }

    fn len(&self) -> usize {
        self.taps
    }

    fn nbr_sincs(&self) -> usize {
        self.table.len()
    }
}

/// Dot product of two equal-length slices whose length is a multiple of 8 (vectorises).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum()
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let px = std::f64::consts::PI * x;
        px.sin() / px
    }
}

/// Modified Bessel function of the first kind, order 0 (power series; converges for all x used here).
fn bessel_i0(x: f64) -> f64 {
    let q = x * x / 4.0;
    let (mut term, mut sum, mut k) = (1.0f64, 1.0f64, 1.0f64);
    while term > sum * 1e-17 {
        term *= q / (k * k);
        sum += term;
        k += 1.0;
    }
    sum
}

fn gcd(mut a: u32, mut b: u32) -> u32 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sine(freq_hz: f64, rate_hz: u32, n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| {
                (2.0 * std::f64::consts::PI * freq_hz * i as f64 / rate_hz as f64).sin() as f32
            })
            .collect()
    }

    /// Power of `x` at `freq_hz` (projection on a sine/cosine pair over a whole number of periods).
    fn tone_power(x: &[f32], freq_hz: f64, rate_hz: u32) -> f64 {
        let (mut c, mut s) = (0.0f64, 0.0f64);
        for (i, v) in x.iter().enumerate() {
            let ph = 2.0 * std::f64::consts::PI * freq_hz * i as f64 / rate_hz as f64;
            c += *v as f64 * ph.cos();
            s += *v as f64 * ph.sin();
        }
        let n = x.len() as f64;
        2.0 * (c * c + s * s) / (n * n)
    }

    #[test]
    fn same_rate_is_a_copy() {
        let x = sine(440.0, 16_000, 1234);
        assert_eq!(resample(&x, 16_000, 16_000).unwrap(), x);
    }

    #[test]
    fn sine_at_44k1_keeps_its_frequency_and_no_spurious_energy() {
        let x = sine(1000.0, 44_100, 44_100 * 2);
        let y = resample(&x, 44_100, 16_000).unwrap();
        assert_eq!(y.len(), 32_000);
        // Middle second: 1000 whole periods at 16 kHz.
        let mid = &y[8_000..24_000];
        let total: f64 = mid.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / mid.len() as f64;
        let tone = tone_power(mid, 1000.0, 16_000);
        assert!((tone - 0.5).abs() < 1e-3, "tone power {tone}");
        let spurious_db = 10.0 * ((total - tone).max(1e-30) / tone).log10();
        eprintln!("1 kHz at 44.1 kHz → 16 kHz: spurious energy {spurious_db:.1} dB");
        assert!(spurious_db < -60.0, "spurious energy {spurious_db:.1} dB");
        // The tone is where it should be: a 1 Hz mistuning would leave a visible residual.
        assert!(tone_power(mid, 1001.0, 16_000) < 1e-4);
    }

    #[test]
    fn output_is_aligned_with_the_input_clock() {
        // A 1 kHz sine at 48 kHz decimated by 3 must equal the 16 kHz sine sample for sample.
        let x = sine(1000.0, 48_000, 48_000);
        let y = resample(&x, 48_000, 16_000).unwrap();
        let want = sine(1000.0, 16_000, 16_000);
        let err = crate::tensor_util::rel_l2_slice(&y[1000..15000], &want[1000..15000]);
        assert!(err < 1e-4, "rel err {err}");
    }

    #[test]
    fn upsampling_is_aligned_too() {
        let x = sine(700.0, 8_000, 8_000);
        let y = resample(&x, 8_000, 16_000).unwrap();
        assert_eq!(y.len(), 16_000);
        let want = sine(700.0, 16_000, 16_000);
        let err = crate::tensor_util::rel_l2_slice(&y[1000..15000], &want[1000..15000]);
        assert!(err < 1e-4, "rel err {err}");
    }

    #[test]
    fn chunked_pushes_equal_one_push() {
        let x: Vec<f32> = (0..20_000)
            .map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0)
            .collect();
        let whole = resample(&x, 22_050, 16_000).unwrap();
        let mut r = StreamResampler::new(22_050, 16_000).unwrap();
        let mut out = Vec::new();
        for piece in x.chunks(777) {
            r.push(piece, &mut out).unwrap();
        }
        r.finish(&mut out).unwrap();
        assert_eq!(out, whole);
    }

    #[test]
    fn lengths_follow_librosa() {
        for (n, from) in [
            (1001usize, 44_100u32),
            (12_345, 44_100),
            (1005, 32_000),
            (3, 96_000),
        ] {
            let y = resample(&vec![0.1; n], from, 16_000).unwrap();
            assert_eq!(
                y.len() as u64,
                output_len(n as u64, from, 16_000),
                "{n} @ {from}"
            );
        }
        assert_eq!(soxr_len(1005, 32_000, 16_000), 503);
        assert_eq!(soxr_len(1001, 44_100, 16_000), 363);
    }

    #[test]
    fn awkward_rates_use_the_interpolated_table() {
        // gcd(44_101, 16_000) = 1: 16 000 exact phases would be too many.
        let x = sine(1000.0, 44_101, 44_101);
        let y = resample(&x, 44_101, 16_000).unwrap();
        let want = sine(1000.0, 16_000, y.len());
        let err = crate::tensor_util::rel_l2_slice(&y[1000..15000], &want[1000..15000]);
        assert!(err < 1e-4, "rel err {err}");
    }

    #[test]
    fn zero_rate_is_an_error() {
        let err = StreamResampler::new(0, 16_000)
            .err()
            .expect("zero rate must fail");
        assert!(err.to_string().contains("zero"), "{err}");
    }
}
