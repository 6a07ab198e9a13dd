//! Short-time analysis shared by the acoustic tools: framing, frame RMS and Hann-windowed magnitude
//! spectra (realfft). Frames are not centred: frame `k` covers samples `k·hop .. k·hop + n_fft`, and a
//! clip shorter than one frame is zero-padded to one frame.

use std::sync::Arc;

use realfft::{RealFftPlanner, RealToComplex};

/// Frame layout for a clip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Framing {
    pub n_fft: usize,
    pub hop: usize,
}

impl Framing {
    /// ≈ 32 ms frames (a power of two) with a quarter-frame hop: 512 / 128 at 16 kHz.
    pub fn for_rate(sample_rate_hz: u32) -> Self {
        let n_fft = ((sample_rate_hz as f64 * 0.032).round() as usize)
            .max(16)
            .next_power_of_two();
        Self {
            n_fft,
            hop: n_fft / 4,
        }
    }

    pub fn n_frames(&self, len: usize) -> usize {
        if len <= self.n_fft {
            1
        } else {
            1 + (len - self.n_fft) / self.hop
        }
    }

    /// The samples of frame `k`, zero-padded to `n_fft`.
    pub fn frame(&self, samples: &[f32], k: usize, out: &mut [f32]) {
        let start = (k * self.hop).min(samples.len());
        let end = (start + self.n_fft).min(samples.len());
        out[..end - start].copy_from_slice(&samples[start..end]);
        out[end - start..].iter_mut().for_each(|v| *v = 0.0);
    }
}

/// Root-mean-square of each frame.
pub fn frame_rms(samples: &[f32], framing: Framing) -> Vec<f64> {
    let mut buf = vec![0.0f32; framing.n_fft];
    (0..framing.n_frames(samples.len()))
        .map(|k| {
            framing.frame(samples, k, &mut buf);
            let energy: f64 = buf.iter().map(|&v| (v as f64) * (v as f64)).sum();
            (energy / framing.n_fft as f64).sqrt()
        })
        .collect()
}

/// Magnitude spectra (`n_fft / 2 + 1` bins per frame) of Hann-windowed frames.
pub struct Spectrogram {
    pub framing: Framing,
    pub sample_rate_hz: u32,
    pub frames: Vec<Vec<f32>>,
}

impl Spectrogram {
    pub fn new(samples: &[f32], sample_rate_hz: u32, framing: Framing) -> Self {
        let fft: Arc<dyn RealToComplex<f32>> =
            RealFftPlanner::<f32>::new().plan_fft_forward(framing.n_fft);
        let window = hann(framing.n_fft);
        let mut input = fft.make_input_vec();
        let mut spectrum = fft.make_output_vec();
        let mut scratch = fft.make_scratch_vec();
        let frames = (0..framing.n_frames(samples.len()))
            .map(|k| {
                framing.frame(samples, k, &mut input);
                input.iter_mut().zip(&window).for_each(|(v, w)| *v *= w);
                fft.process_with_scratch(&mut input, &mut spectrum, &mut scratch)
                    .expect("realfft buffers come from the same plan");
                spectrum.iter().map(|c| c.norm()).collect()
            })
            .collect();
        Self {
            framing,
            sample_rate_hz,
            frames,
        }
    }

    /// Centre frequency of bin `k`.
    pub fn bin_hz(&self, k: usize) -> f64 {
        k as f64 * self.sample_rate_hz as f64 / self.framing.n_fft as f64
    }

    /// Seconds between frames.
    pub fn hop_s(&self) -> f64 {
        self.framing.hop as f64 / self.sample_rate_hz as f64
    }
}

/// Periodic Hann window (as used for spectral analysis).
pub fn hann(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| {
            let phase = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
            (0.5 - 0.5 * phase.cos()) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn framing_covers_the_clip() {
        let f = Framing::for_rate(16_000);
        assert_eq!((f.n_fft, f.hop), (512, 128));
        assert_eq!(f.n_frames(100), 1);
        assert_eq!(f.n_frames(512 + 128 * 3), 4);
    }

    #[test]
    fn sine_peaks_at_its_bin() {
        let sr = 16_000;
        let x: Vec<f32> = (0..4096)
            .map(|i| (2.0 * std::f32::consts::PI * 1000.0 * i as f32 / sr as f32).sin())
            .collect();
        let s = Spectrogram::new(&x, sr, Framing::for_rate(sr));
        let frame = &s.frames[2];
        let peak = (0..frame.len())
            .max_by(|&a, &b| frame[a].total_cmp(&frame[b]))
            .expect("non-empty spectrum");
        assert_eq!(s.bin_hz(peak), 1000.0);
        let rms = frame_rms(&x, s.framing);
        assert!((rms[1] - 0.5f64.sqrt()).abs() < 1e-3, "{}", rms[1]);
    }
}
