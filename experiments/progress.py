"""A run's progress, one step per evaluation: a live bar on a terminal, and one plain line per evaluation
anywhere else (a log file, `tee`, CI), where a bar's carriage returns would pile up into one unreadable line."""
import sys
import time


def progress(total: int, initial: int, desc: str, stream=None):
    """A context manager with tqdm's `update()` and `set_postfix(**fields)`, counting evaluations from
    `initial` (a resumed run's done chunks) to `total`; a tqdm bar where `stream` (stderr) is a terminal."""
    stream = sys.stderr if stream is None else stream
    if stream.isatty():
        from tqdm import tqdm
        return tqdm(total=total, initial=initial, desc=desc, unit="eval", dynamic_ncols=True, file=stream)
    return LineProgress(total, initial, desc, stream)


class LineProgress:
    """Prints `desc n/total  t s  key=value ...` once per `update()`, with the seconds since the last update
    (since the start, for the first), flushed so that a log followed with `tail -f` is current."""

    def __init__(self, total: int, initial: int, desc: str, stream):
        self.total, self.n, self.desc, self.stream = total, initial, desc, stream
        self._postfix: dict = {}
        self._last = time.perf_counter()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def set_postfix(self, **fields):
        """The fields that the next line shows after the count and time."""
        self._postfix = fields

    def write(self, text: str, file=None):
        """Prints a line of its own (tqdm's `write`, which keeps a live bar intact)."""
        print(text, file=self.stream if file is None else file, flush=True)

    def update(self, n: int = 1):
        """Counts `n` more evaluations done and prints their line."""
        self.n += n
        now = time.perf_counter()
        fields = "".join(f"  {k}={v}" for k, v in self._postfix.items())
        print(f"{self.desc} {self.n}/{self.total}  {now - self._last:.1f} s{fields}", file=self.stream, flush=True)
        self._last = now
