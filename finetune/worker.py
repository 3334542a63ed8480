"""``python -m finetune.worker``: the adaptation worker process of a data dir.

The app starts it when a run is queued (and it exits after a while with nothing to do); it can
also run as a service of its own. The database URL comes from ``--db`` or ``VITATOUCH_DB_URL``.
"""

from __future__ import annotations

import argparse
import os
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m finetune.worker", description=__doc__)
    p.add_argument("--data-dir", default="data")
    p.add_argument("--db", default=os.environ.get("VITATOUCH_DB_URL"))
    p.add_argument("--checkpoint", help="base checkpoint (default: the shipped one)")
    p.add_argument("--idle-exit", type=float, default=600, help="exit after this many idle seconds")
    p.add_argument("--poll", type=float, default=1.0, help="seconds between looks at the queue")
    p.add_argument("--once", action="store_true", help="run what is queued, then exit")
    p.add_argument("--nice", type=int, default=10, help="lower priority than the app's chat (0: the same)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    args = p.parse_args(argv)
    # Training runs beside the operators' chat on the same few cores: it yields to them, so a
    # run slows down a little and answers hardly at all (benchmarks/load.py measures it).
    if args.nice:
        try:
            os.nice(args.nice)
        except OSError:
            pass
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from finetune.jobs import serve
    from vitatouch.errors import VitaTouchError

    try:
        return serve(
            args.data_dir,
            db_url=args.db,
            checkpoint=args.checkpoint,
            poll_s=args.poll,
            idle_exit_s=args.idle_exit,
            once=args.once,
        )
    except VitaTouchError as exc:
        print(f"vitatouch worker: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
