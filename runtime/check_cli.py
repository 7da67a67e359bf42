"""`sharp-check MODELS`: run every model file's canary on this machine and provider, print the verdicts.

Exit 0 when every file meets its recorded bounds, 1 when any fails or cannot be checked (a file without a
canary, a changed canary, a provider that cannot run), 130 when interrupted (`runtime.cli_errors`). The
same check runs inside `sharp-run --verify`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.verify import FileCheck

if TYPE_CHECKING:
    from runtime.engines.base import EngineOptions


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sharp-check",
        description="Verify an exported models folder on this machine: each file's canary inputs are run "
        "with the chosen provider and compared with the export's reference outputs and bounds.",
    )
    p.add_argument("models", type=Path, help="folder written by sharp-export")
    p.add_argument("--provider", default="cpu", help="cpu, cuda, tensorrt or openvino (default cpu)")
    p.add_argument("--precision-hint", choices=("f32", "bf16"), default=None,
                   help="--provider openvino only: f32 (default) or bf16, judged by the stage's drift bounds")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="root of compiled-model caches (default: MODELS/.sharp-cache)")
    p.add_argument("--threads", type=int, default=None,
                   help="intra-op threads (default and maximum: the CPUs this process may use)")
    p.add_argument("--oversubscribe", action="store_true", help="allow more threads than CPUs")
    p.add_argument("--json", type=Path, default=None, help="also write the verdicts as JSON to this file")
    return p


def check_folder(models_dir: Path, provider: str = "cpu", threads: int | None = None,
                 engine_options: EngineOptions | None = None) -> list[FileCheck]:
    """Open every file the manifest lists (sha256 and contract checked) and run its canary.

    A file an engine computes in reduced precision (OpenVINO bf16) is judged by its stage's drift bounds."""
    from runtime.core.cpu import available_cpus
    from runtime.session import RuntimeModelError, open_stage, read_manifest
    from runtime.verify import check_file

    manifest = read_manifest(models_dir)
    threads = available_cpus() if threads is None else threads
    checks = []
    for name, entry in sorted(manifest.entries.items()):
        try:
            sess = open_stage(models_dir, str(entry.get("stage")), manifest, provider, threads, file_name=name,
                              options=engine_options)
        except RuntimeModelError as e:
            checks.append(FileCheck(file=name, stage=str(entry.get("stage")), precision=str(entry.get("precision")),
                                    provider=provider, error=str(e)))
            continue
        reduced = sess.reduced_precision
        label = f"{provider}-{sess.engine['inference_precision']}" if reduced else provider
        checks.append(check_file(sess.run, entry, models_dir, label, judge=sess.judge))
    return checks


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from runtime.cli_errors import exit_status
    from runtime.core.validate import ValidationError
    from runtime.interrupt import StopOnSignal
    from runtime.session import RuntimeModelError

    return exit_status("sharp-check", lambda _: check(args), StopOnSignal(), (RuntimeModelError, ValidationError))


def check(args: argparse.Namespace) -> int:
    """Check the folder, print the table and the verdict line, write --json; 1 when any file fails."""
    from runtime.core.atomic import atomic_write_bytes
    from runtime.core.validate import check_output_file, thread_count
    from runtime.engines import EngineOptions, check_choice
    from runtime.verify import format_table

    options = EngineOptions(precision_hint=args.precision_hint, cache_dir=args.cache_dir)
    check_choice(args.provider, options)
    args.threads = thread_count(args.threads, args.oversubscribe)
    if args.json is not None:
        check_output_file(args.json, list(args.models.iterdir()) if args.models.is_dir() else [], "--json")
    checks = check_folder(args.models, args.provider, args.threads, options)
    if not checks:
        print(f"sharp-check: error: {args.models} lists no model files", file=sys.stderr)
        return 1
    print(format_table(checks))
    failed = [c for c in checks if not c.ok]
    seconds = ", ".join(f"{c.file} {c.seconds:.2f} s" for c in checks if c.error is None)
    from runtime.engines import label_of

    print(f"sharp-check: {len(checks) - len(failed)} of {len(checks)} file(s) pass on provider "
          f"{label_of(args.provider, options)}"
          + (f" (canary run time: {seconds})" if seconds else ""))
    if args.json is not None:
        from runtime.core.cpu import cpu_info

        doc = {"format": "sharp-check report", "cpu": cpu_info(), "provider": label_of(args.provider, options),
               "files": [c.as_dict() for c in checks]}
        atomic_write_bytes(args.json, (json.dumps(doc, indent=2) + "\n").encode())
    for c in failed:
        print(f"sharp-check: FAIL {c.file}: {'; '.join(c.failures())}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
