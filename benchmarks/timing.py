"""What the benchmark scripts share: the timer (best wall time of repeated calls after a warm-up)
and the ``--malloc`` option (whether glibc keeps freed memory, as the dscrl commands run)."""

import time


def best_time(fn, repeats: int) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``fn`` (after one warm-up call)."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def add_malloc_option(parser, runs_as: str) -> None:
    """``--malloc keep|default`` on ``parser``; ``runs_as`` says what keeps freed memory the same way
    ("the dscrl commands do")."""
    parser.add_argument("--malloc", choices=("keep", "default"), default="keep",
                        help=f"keep: glibc keeps freed memory for reuse (dscrl.memory.keep_freed_memory), as {runs_as}; "
                             "process-wide, so peers timed in the same run get it too; default: glibc's own thresholds")


def apply_malloc(choice: str) -> str:
    """Sets the allocator as ``--malloc`` chose; returns the words the benchmark prints for it."""
    from dscrl.memory import keep_freed_memory

    kept = choice == "keep" and keep_freed_memory()
    return "freed memory kept (dscrl.memory)" if kept else "glibc defaults"
