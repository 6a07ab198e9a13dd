"""Warm-up inputs for scripts/bench-peers.sh: the camera image mirrored and the WAV reversed, so that
they have the measured inputs' sizes (the same prompt length) but miss echovla's encoder cache.

    python benches/peers/warmup_media.py IMAGE WAV OUT_DIR   -> OUT_DIR/warmup.jpg, OUT_DIR/warmup.wav
"""

import os
import sys

import soundfile as sf
from PIL import Image, ImageOps

image, wav, out = sys.argv[1:4]
os.makedirs(out, exist_ok=True)
ImageOps.mirror(Image.open(image).convert("RGB")).save(os.path.join(out, "warmup.jpg"), quality=95)
samples, sr = sf.read(wav, dtype="float32", always_2d=False)
sf.write(os.path.join(out, "warmup.wav"), samples[::-1], sr, subtype="PCM_16")
