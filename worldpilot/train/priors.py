"""Open the WAM prior source for training: the on-disk cache (default) or the frozen WAM online.

Returns the source and what the policy needs to know about the priors: the latent width Cz, the WAM
directory and settings to run online at evaluation, whether the WAM is action-free, and the
trajectory's step rate relative to the policy (Align_K's time grid).
"""

from __future__ import annotations

from worldpilot.errors import UserError

UNCERTAINTY_DRAWS = 4  # the online WAM's draws for an uncertainty-gated policy trained without a cache


def open_prior_source(dataset, priors: str | None, wam: str | None, online: bool, need_image: bool,
                      seed: int = 0, need_uncertainty: bool = False):
    from worldpilot.wam.cache import PRIOR_FIELDS, PriorCache, PriorCacheError
    from worldpilot.wam.common import wam_location
    from worldpilot.wam.source import CachedPriors, OnlineWam
    from worldpilot.wam.tiny_wam import load_wam

    if online:
        if wam is None and priors:
            from worldpilot.wam.cache import read_prior_record

            wam = read_prior_record(priors).wam
        if wam is None:
            raise UserError("--online-wam needs --wam DIR (or --priors whose manifest names the WAM)")
        model = load_wam(wam)
        cfg = model.cfg
        draws = UNCERTAINTY_DRAWS if need_uncertainty else 0
        return OnlineWam(model, cfg.num_steps, cfg.num_steps, seed, decode_images=need_image,
                         uncertainty_draws=draws), {
            "latent_dim": cfg.token_dim, "wam": wam_location(wam), "steps": cfg.num_steps,
            "latent_step": cfg.num_steps, "action_free": cfg.action_free, "trajectory_rate": 1.0,
            "uncertainty_draws": draws}

    if priors is None:
        raise UserError("this preset needs WAM priors: pass --priors DIR (from `worldpilot precompute`) "
                         "or --online-wam --wam DIR")
    cache = PriorCache(priors, expect={"dataset_fingerprint": dataset.fingerprint})
    rec = cache.record
    if need_image and "image" not in cache.fields:
        raise PriorCacheError(f"{priors}/manifest.json: the decoded-image preset needs decoded future images; "
                              "re-run `worldpilot precompute --decode-images`")
    if need_uncertainty and "uncertainty" not in cache.fields:
        raise PriorCacheError(f"{priors}/manifest.json: --uncertainty-gate needs the WAM's uncertainty in the cache "
                              "(field 'uncertainty'); precompute it with `worldpilot precompute --uncertainty-draws 4`")
    ref = wam or rec.wam
    if wam and rec.source == "tiny-wam":
        wam_hash = load_wam(wam).hash
        if wam_hash != rec.wam_hash:
            raise PriorCacheError(f"{priors}/manifest.json: field 'wam_hash' is {rec.wam_hash!r} but --wam {wam} "
                                  f"has {wam_hash!r}; the cache was made by another WAM")
    latent = cache.shape("latent")
    info = {"latent_dim": int(latent[-1]) if latent is not None else 16, "wam": ref, "steps": rec.steps,
            "latent_step": rec.latent_step, "action_free": rec.action_free, "trajectory_rate": rec.trajectory_rate,
            "uncertainty_draws": rec.uncertainty_draws if need_uncertainty else 0}
    fields = tuple(f for f in PRIOR_FIELDS if f in cache.fields
                   and (f != "image" or need_image) and (f != "uncertainty" or need_uncertainty))
    return CachedPriors(cache, fields), info


# what every cache of one training run must agree on (a sample's prior must not depend on which dataset it is from)
_AGREE = ("latent_dim", "steps", "latent_step", "action_free", "trajectory_rate")


def open_concat_priors(dataset, caches: tuple, wam: str | None, need_image: bool, need_uncertainty: bool):
    """(source, info) for a ConcatDataset (`train --extra-data`): dataset j's samples read cache `caches[j]`,
    each checked against its own dataset's fingerprint; the caches must come from the same WAM with the same
    settings, fields and trajectory units, else a PriorCacheError names the first that differs."""
    from worldpilot.wam.cache import PriorCacheError
    from worldpilot.wam.source import ConcatPriors

    parts = [open_prior_source(d, priors=c, wam=wam, online=False, need_image=need_image,
                               need_uncertainty=need_uncertainty) for d, c in zip(dataset.datasets, caches, strict=True)]
    (first, info), first_dir = parts[0], caches[0]
    for (src, other), where in zip(parts[1:], caches[1:]):
        m0, m = first.cache.manifest, src.cache.manifest
        checks = [(k, info.get(k), other.get(k)) for k in _AGREE] + [
            (k, m0.get(k), m.get(k)) for k in ("wam_hash", "trajectory_units", "source")] + [
            ("fields", sorted(first.fields), sorted(src.fields))]
        for key, want, found in checks:
            if want != found:
                raise PriorCacheError(f"--extra-priors {where}: '{key}' expected {want!r} (as in --priors {first_dir}), "
                                      f"found {found!r}; every dataset's cache must come from the same WAM and settings")
    return ConcatPriors([p[0] for p in parts]), info
