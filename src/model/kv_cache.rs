//! Key/value cache of the text decoder: one preallocated buffer per layer, written in place with
//! `slice_set` and grown by doubling (never `Tensor::cat` per step, which copies the whole cache), and
//! truncatable so that a session can roll back to a cached prompt prefix.

use candle_core::{Result, Tensor};

/// Sequence axis of the cached `[batch, kv_heads, seq, head_dim]` tensors.
const SEQ_DIM: usize = 2;

#[derive(Debug, Clone, Default)]
struct LayerCache {
    k: Option<Tensor>,
    v: Option<Tensor>,
}

#[derive(Debug, Clone)]
pub struct KvCache {
    layers: Vec<LayerCache>,
    len: usize,
    capacity: usize,
    initial_capacity: usize,
}

impl KvCache {
    pub fn new(num_layers: usize, initial_capacity: usize) -> Self {
        Self {
            layers: vec![LayerCache::default(); num_layers],
            len: 0,
            capacity: 0,
            initial_capacity: initial_capacity.max(1),
        }
    }

    /// Tokens cached so far.
    pub fn seq_len(&self) -> usize {
        self.len
    }

    /// Drops everything after the first `len` tokens.
    pub fn truncate(&mut self, len: usize) {
        self.len = self.len.min(len);
    }

    /// Empties the cache and frees its memory.
    pub fn reset(&mut self) {
        for layer in &mut self.layers {
            *layer = LayerCache::default();
        }
        self.len = 0;
        self.capacity = 0;
    }

    /// Makes room for `extra` more tokens in every layer (called once per forward, before the layers).
    pub fn reserve(&mut self, extra: usize) {
        let needed = self.len + extra;
        if needed <= self.capacity {
            return;
        }
        let mut capacity = self.capacity.max(self.initial_capacity);
        while capacity < needed {
            capacity *= 2;
        }
        // Buffers are reallocated lazily in `append`, where the shapes are known.
        self.capacity = capacity;
    }

    /// Writes layer `layer`'s new keys/values at the current position and returns views of everything
    /// cached for that layer, the new tokens included. `commit` advances the length after the last layer.
    pub fn append(&mut self, layer: usize, k: &Tensor, v: &Tensor) -> Result<(Tensor, Tensor)> {
        let new = k.dim(SEQ_DIM)?;
        let start = self.len;
        let capacity = self.capacity.max(start + new);
        let slot = &mut self.layers[layer];
        let k_all = write(&mut slot.k, k, start, capacity)?;
        let v_all = write(&mut slot.v, v, start, capacity)?;
        Ok((
            k_all.narrow(SEQ_DIM, 0, start + new)?,
            v_all.narrow(SEQ_DIM, 0, start + new)?,
        ))
    }

    /// Advances the cached length by `new` tokens (after all layers appended them).
    pub fn commit(&mut self, new: usize) {
        self.len += new;
    }
}

/// An owned copy of the first tokens of every layer of a [`KvCache`] (the prefix cache's entry):
/// nothing it holds is shared with the cache it was taken from, which goes on writing in place.
#[derive(Debug, Clone)]
pub struct KvSnapshot {
    layers: Vec<(Tensor, Tensor)>,
    len: usize,
}

impl KvSnapshot {
    /// Tokens it holds.
    pub fn seq_len(&self) -> usize {
        self.len
    }

    /// Bytes of its keys and values.
    pub fn bytes(&self) -> usize {
        self.layers
            .iter()
            .map(|(k, v)| (k.elem_count() + v.elem_count()) * k.dtype().size_in_bytes())
            .sum()
    }
}

impl KvCache {
    /// A copy of the first `len` cached tokens.
    pub fn snapshot(&self, len: usize) -> Result<KvSnapshot> {
        if len > self.len {
            candle_core::bail!("a snapshot of {len} tokens from a cache of {}", self.len)
        }
        let layers = self
            .layers
            .iter()
            .map(|l| match (&l.k, &l.v) {
                (Some(k), Some(v)) => Ok((owned_prefix(k, len)?, owned_prefix(v, len)?)),
                _ => candle_core::bail!("a snapshot of a layer that was never written"),
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(KvSnapshot { layers, len })
    }

    /// Replaces the contents with a copy of `snapshot` (room for more tokens is made as usual).
    pub fn restore(&mut self, snapshot: &KvSnapshot) -> Result<()> {
        if snapshot.layers.len() != self.layers.len() {
            candle_core::bail!(
                "a snapshot of {} layers restored into a cache of {}",
                snapshot.layers.len(),
                self.layers.len()
            )
        }
        self.reset();
        self.reserve(snapshot.len);
        let capacity = self.capacity;
        for (slot, (k, v)) in self.layers.iter_mut().zip(&snapshot.layers) {
            write(&mut slot.k, k, 0, capacity)?;
            write(&mut slot.v, v, 0, capacity)?;
        }
        self.len = snapshot.len;
        Ok(())
    }
}

/// The first `len` tokens of a layer buffer, in a buffer of their own.
fn owned_prefix(buf: &Tensor, len: usize) -> Result<Tensor> {
    let mut shape = buf.dims().to_vec();
    shape[SEQ_DIM] = len;
    let out = Tensor::zeros(shape, buf.dtype(), buf.device())?;
    out.slice_set(&buf.narrow(SEQ_DIM, 0, len)?.contiguous()?, SEQ_DIM, 0)?;
    Ok(out)
}

/// Writes `src` at `start` into `buf`, (re)allocating it to `capacity` when too small.
fn write(buf: &mut Option<Tensor>, src: &Tensor, start: usize, capacity: usize) -> Result<Tensor> {
    let needs_alloc = match buf {
        Some(b) => b.dim(SEQ_DIM)? < capacity,
        None => true,
    };
    if needs_alloc {
        let mut shape = src.dims().to_vec();
        shape[SEQ_DIM] = capacity;
        let fresh = Tensor::zeros(shape, src.dtype(), src.device())?;
        if let Some(old) = buf.as_ref() {
            if start > 0 {
                // A narrow along the sequence axis is strided when there are several heads.
                let kept = old.narrow(SEQ_DIM, 0, start)?.contiguous()?;
                fresh.slice_set(&kept, SEQ_DIM, 0)?;
            }
        }
        *buf = Some(fresh);
    }
    let b = buf.as_ref().expect("the buffer was allocated above");
    b.slice_set(&src.contiguous()?, SEQ_DIM, start)?;
    Ok(b.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn a_snapshot_is_a_copy_that_restores_exactly() -> Result<()> {
        let dev = Device::Cpu;
        let mut cache = KvCache::new(2, 4);
        let kv = |seed: f32, n: usize| {
            Tensor::arange(0f32, (2 * n * 3) as f32, &dev)?
                .affine(1.0, seed as f64)?
                .reshape((1, 2, n, 3))
        };
        cache.reserve(3);
        for layer in 0..2 {
            cache.append(layer, &kv(layer as f32, 3)?, &kv(10.0 + layer as f32, 3)?)?;
        }
        cache.commit(3);
        let snap = cache.snapshot(2)?;
        assert_eq!(snap.seq_len(), 2);
        assert_eq!(snap.bytes(), 2 * 2 * (2 * 2 * 3) * 4);
        // The source goes on writing in place over the snapshotted rows: the snapshot keeps its own.
        cache.truncate(1);
        cache.reserve(1);
        for layer in 0..2 {
            cache.append(layer, &kv(100.0, 1)?, &kv(100.0, 1)?)?;
        }
        cache.commit(1);
        let mut restored = KvCache::new(2, 4);
        restored.restore(&snap)?;
        assert_eq!(restored.seq_len(), 2);
        restored.reserve(1);
        let (k, _) = restored.append(0, &kv(7.0, 1)?, &kv(7.0, 1)?)?;
        let want = kv(0.0, 3)?.narrow(2, 0, 2)?;
        assert_eq!(
            k.narrow(2, 0, 2)?.flatten_all()?.to_vec1::<f32>()?,
            want.flatten_all()?.to_vec1::<f32>()?
        );
        Ok(())
    }

    #[test]
    fn grows_truncates_and_keeps_contents() -> Result<()> {
        let dev = Device::Cpu;
        let mut cache = KvCache::new(1, 2);
        let mut all = Vec::new();
        for step in 0..5 {
            let t = Tensor::full(step as f32, (1, 1, 1, 2), &dev)?;
            cache.reserve(1);
            let (k, _) = cache.append(0, &t, &t)?;
            cache.commit(1);
            all.push(step as f32);
            let got: Vec<f32> = k.flatten_all()?.to_vec1()?;
            let want: Vec<f32> = all.iter().flat_map(|&x| [x, x]).collect();
            assert_eq!(got, want);
        }
        cache.truncate(2);
        let t = Tensor::full(9f32, (1, 1, 1, 2), &dev)?;
        cache.reserve(1);
        let (k, _) = cache.append(0, &t, &t)?;
        cache.commit(1);
        assert_eq!(
            k.flatten_all()?.to_vec1::<f32>()?,
            vec![0., 0., 1., 1., 9., 9.]
        );
        assert_eq!(cache.seq_len(), 3);
        assert_eq!(k.dtype(), DType::F32);
        Ok(())
    }

    #[test]
    fn grows_with_several_heads_when_a_block_overflows() -> Result<()> {
        // [1, 2 heads, seq, 3], three tokens per append into room for four: the second append
        // reallocates while the kept part (3 of 4 rows) is a strided view.
        let dev = Device::Cpu;
        let mut cache = KvCache::new(1, 4);
        let mut want = [Vec::new(), Vec::new()];
        for step in 0..3 {
            let t = Tensor::arange(0f32, 18., &dev)?
                .affine(1.0, 100.0 * step as f64)?
                .reshape((1, 2, 3, 3))?;
            for (h, w) in want.iter_mut().enumerate() {
                w.extend((0..9).map(|i| (100 * step + 9 * h + i) as f32));
            }
            cache.reserve(3);
            let (k, _) = cache.append(0, &t, &t)?;
            cache.commit(3);
            let got: Vec<f32> = k.flatten_all()?.to_vec1()?;
            assert_eq!(got, want.concat(), "after {} tokens", 3 * (step + 1));
        }
        Ok(())
    }
}
