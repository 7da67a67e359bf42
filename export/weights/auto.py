"""`sharp-export --weights auto`: fill each stage's empty weights flag from the cache, saying which file.

Per stage the sources are tried in the order `sources.py` lists them and the first one cached is used
(verified against the lock first); a flag given on the command line is kept. With `download` the
stage's first source is fetched when none is cached; otherwise nothing is ever downloaded, and a
stage without cached weights is exported UNTRAINED as before.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from export.weights.sources import Source, stage_sources
from export.weights.store import Cache, mirror_from_env
from runtime.stages import WEIGHTS_FLAGS, weights_needed


def _norm(name: str) -> str:
    return "".join(c for c in name.lower() if c.isalnum())


def candidates(stage: str, args: argparse.Namespace) -> list[Source]:
    """The stage's sources this export can use, in the order to try them."""
    sources = stage_sources(stage)
    if stage == "depth":
        backend = getattr(args, "depth_backend", None)
        if backend is None:  # this sharp-export has one depth network: DPT-Hybrid
            return [s for s in sources if s.variant == "dpt-hybrid"]
        wanted = _norm(str(backend))
        return [s for s in sources if wanted in {_norm(s.variant or ""), *map(_norm, s.aliases)}]
    if stage == "detector" and getattr(args, "detector_variant", None) == "yolov7":
        return sorted(sources, key=lambda s: s.variant != "yolov7")  # asked for the large one: prefer it
    return sources


def fill_from_cache(args: argparse.Namespace, stages: list[str], download: bool = False,
                    log: Callable[[str], None] = print, cache: Cache | None = None) -> None:
    """Set args.<stage>_weights (and detector_variant) from the cache for the stages being exported."""
    cache = cache or Cache(log=log)
    needed = list(dict.fromkeys(s for name in stages for s in weights_needed(name)))
    for stage in needed:
        given = [f for f, of in WEIGHTS_FLAGS.items() if getattr(args, f, None) is not None and of == stage]
        if given:
            log(f"{stage}: --{given[0].replace('_', '-')} given, kept: {getattr(args, given[0])}")
            continue
        sources = candidates(stage, args)
        if not sources:
            log(f"{stage}: no known source for --depth-backend {getattr(args, 'depth_backend', None)}; "
                "exported UNTRAINED")
            continue
        entry = next((e for e in (cache.cached(s) for s in sources) if e is not None), None)
        if entry is None and download:
            entry = cache.fetch(sources[0], mirror=mirror_from_env())
        if entry is None:
            log(_untrained_line(stage, sources, cache))
            continue
        setattr(args, entry.source.flag, entry.path)
        if stage == "detector":
            args.detector_variant = entry.source.variant
        at = f"@{entry.revision}" if entry.revision else ""
        trunk = " (trunk only: the pose heads stay UNTRAINED)" if entry.source.flag == "backbone_weights" else ""
        log(f"{stage}: {entry.path} ({entry.source.name}{at}, {entry.source.licence}){trunk}")
    if getattr(args, "depth_backend", None) in (None, "dpt-hybrid") and "depth" in needed:
        other = [s for s in stage_sources("depth") if s.variant != "dpt-hybrid" and cache.revisions(s)]
        if other:
            log(f"depth: {', '.join(s.name for s in other)} is cached but --depth-backend is dpt-hybrid, so depth "
                f"uses DPT-Hybrid (--depth-backend {other[0].variant} takes it)")


def _untrained_line(stage: str, sources: list[Source], cache: Cache) -> str:
    hint = f"`sharp-weights fetch {sources[0].name}` or --download"
    if stage == "action":
        hint += ", or train one with `sharp-train action`"
    return f"{stage}: no cached weights in {cache.weights} ({hint}); exported UNTRAINED"
