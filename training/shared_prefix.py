"""The training forward with the shared prompt prefix computed once per batch.

Every training prompt starts with the same tokens (the fixed driving system prompt, then
"<|im_start|>user\n"): ~210 of ~480 tokens. They are run once (batch 1, with gradients), their K/V are
repeated over the batch, and only the per-sample suffix (image, audio, user text, answer) runs B times.
Positions come from transformers' get_rope_index on the whole sequence, so the forward is the same
function as model(**batch) (checked by test_equivalence: equal loss and gradients), at ~60 % of its cost.
"""

import torch
from transformers import DynamicCache


def common_prefix_len(items, stop_id):
    """Length of the token prefix all items share, ending before the first `stop_id` (<|vision_bos|>):
    the multimodal placeholders and what follows differ per sample even where their ids agree."""
    first = items[0]["ids"]
    n = first.index(stop_id)
    for it in items[1:]:
        ids = it["ids"]
        k = 0
        while k < n and ids[k] == first[k]:
            k += 1
        n = k
    return n


def forward_logits(model, b, prefix_len, pooled=None):
    """Logits [B, T - prefix_len, V] of positions prefix_len..T-1 (b: data.collate's batch, labels popped).
    With `pooled` (a dict), also puts there the per-sample mean of the audio and of the image embeddings
    and the per-sample audio embeddings (for the auxiliary heads of train.py)."""
    inner = model.model
    ids, attn = b["input_ids"], b["attention_mask"]
    B, T = ids.shape
    P = prefix_len
    audio_lens = b["feature_attention_mask"].sum(-1)
    pos, _ = inner.get_rope_index(ids, b["image_grid_thw"], None, attn, False, audio_lens, None)
    lm = inner.language_model
    embed = inner.get_input_embeddings()

    cache = DynamicCache(config=model.config.get_text_config())
    lm(inputs_embeds=embed(ids[:1, :P]), position_ids=pos[:, :1, :P], attention_mask=attn[:1, :P],
       cache=cache, use_cache=True, return_dict=True)
    cache.batch_repeat_interleave(B)

    sfx = ids[:, P:]
    emb = embed(sfx)
    audio = inner.get_audio_features(b["input_features"], b["feature_attention_mask"], None,
                                     return_dict=True).last_hidden_state.to(emb.dtype)
    amask = (sfx == model.config.audio_token_index).unsqueeze(-1).expand_as(emb)
    emb = emb.masked_scatter(amask, audio)
    image = torch.cat(inner.get_image_features(b["pixel_values"], b["image_grid_thw"], return_dict=True).pooler_output)
    imask = (sfx == model.config.image_token_index).unsqueeze(-1).expand_as(emb)
    emb = emb.masked_scatter(imask, image.to(emb.dtype))
    if pooled is not None:
        n_audio = (sfx == model.config.audio_token_index).sum(-1).tolist()
        pooled["audio"] = torch.stack([a.mean(0) for a in audio.split(n_audio)])
        n_image = (sfx == model.config.image_token_index).sum(-1).tolist()
        pooled["image"] = torch.stack([a.mean(0) for a in image.split(n_image)])
        pooled["audio_seq"] = audio.split(n_audio)  # per-sample audio-tower outputs (the CTC head of train.py)
    out = lm(inputs_embeds=emb, position_ids=pos[:, :, P:], attention_mask=attn, cache=cache, use_cache=True,
             return_dict=True)
    return model.lm_head(out.last_hidden_state)


def test_equivalence(model, b, prefix_len):
    labels = b["labels"]
    batch = {k: v for k, v in b.items() if k != "labels"}
    ce = torch.nn.functional.cross_entropy
    model.zero_grad()
    full = model(**batch, use_cache=False).logits
    l_full = ce(full[:, :-1].reshape(-1, full.shape[-1]), labels[:, 1:].reshape(-1), ignore_index=-100)
    l_full.backward()
    g_full = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad()
    part = forward_logits(model, batch, prefix_len)
    lab = labels[:, prefix_len:]
    l_part = ce(part[:, :-1].reshape(-1, part.shape[-1]), lab[:, 1:].reshape(-1), ignore_index=-100)
    l_part.backward()
    worst = max(((p.grad - g_full[n]).abs().max() / (g_full[n].abs().max() + 1e-12)).item()
                for n, p in model.named_parameters() if p.grad is not None)
    model.zero_grad()
    dlogit = (full[:, prefix_len:] - part).abs().max().item()
    return l_full.item(), l_part.item(), dlogit, worst
