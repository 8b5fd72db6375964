"""Teacher forcing with drifted inputs (model.shape.augment.noisy_tokens)."""

import torch

from model.shape.augment import noisy_tokens


def _tokens(batch=64, length=9, real=7):
    tokens = torch.rand(batch, length, 3)
    mask = torch.zeros(batch, length, dtype=torch.bool)
    mask[:, :real] = True
    return tokens * mask[..., None], mask


def test_noise_moves_points_only_on_real_rows():
    tokens, mask = _tokens()
    noisy = noisy_tokens(tokens, mask, noise_px=2.0, size_px=256, generator=torch.Generator().manual_seed(0))
    assert noisy.shape == tokens.shape
    assert torch.equal(noisy[..., 0], tokens[..., 0])  # knots untouched (they must stay non-decreasing)
    assert torch.equal(noisy[~mask], tokens[~mask])  # padding untouched
    moved_px = (noisy - tokens)[..., 1:].norm(dim=-1)[mask] * 256
    assert 0.5 < float(moved_px[moved_px > 0].median()) < 6.0  # about the asked 2 px, growing along the wire
    clean = (noisy - tokens).abs().sum(dim=(1, 2)) == 0
    assert 0.1 < float(clean.float().mean()) < 0.45  # about a quarter of the samples stay clean


def test_drift_grows_along_the_sequence():
    tokens, mask = _tokens(batch=2000, length=12, real=12)
    noisy = noisy_tokens(tokens, mask, noise_px=2.0, size_px=256, generator=torch.Generator().manual_seed(1))
    offset_px = (noisy - tokens)[..., 1:].norm(dim=-1) * 256  # (B, L)
    drifted = offset_px.sum(dim=1) > 0
    assert float(offset_px[drifted, -1].mean()) > 1.3 * float(offset_px[drifted, 0].mean())


def test_zero_noise_is_a_no_op_through_batch_loss_default():
    tokens, mask = _tokens()
    same = noisy_tokens(tokens, mask, noise_px=0.0, size_px=256, generator=torch.Generator().manual_seed(0))
    assert torch.equal(same, tokens)
