"""Peak resident memory of a full evaluate.py run (issue: < 2 GB per 512x512 scene).

    python -m benchmarks.evaluate_rss --scene cotton --weights W [other evaluate.py flags]

Runs evaluate.main in this process and prints its wall time and peak RSS
(``ru_maxrss``, which covers the whole process: Python, TensorFlow, the model,
the scene and one chunk of patches).
"""

from __future__ import annotations

import platform
import resource
import sys
import time

from epi_orm_keras.commands import evaluate


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    start = time.perf_counter()
    code = evaluate.main(argv + ["--no-progress"])
    wall = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    print(f"machine {platform.machine()}; date {time.strftime('%Y-%m-%d')}; evaluate.py "
          f"{' '.join(argv)}: exit {code}, {wall:.0f} s, peak RSS {peak:.2f} GiB")
    return code


if __name__ == "__main__":
    sys.exit(main())
