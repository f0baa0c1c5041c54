"""Grouping a stream's frames into messages: every N-th frame, or batches of B consecutive frames.

Pure logic (no zenoh, no shared memory). The stream publisher feeds it either one frame at a
time (`row` + `push`, decimate mode) or many at once (`free_rows` / `free_stamps` filled by
`streams.Stream.read_history`, then `commit`, batch mode).
"""

from __future__ import annotations

import numpy as np

from rtc.gateway import streamcodec
from rtc.gateway.settings import StreamSpec

__all__ = ["Batcher"]


class Batcher:
    """Turns frames into encoded messages (see `rtc.gateway.streamcodec` for the layout).

    Parameters
    ----------
    spec : StreamSpec
        Mode and size (decimation factor, or frames per batch).
    stream : str
        Shared-memory stream name, recorded in each header.
    shape : tuple of int
        Shape of one frame.
    dtype : numpy dtype
        dtype of the frames.
    seq : int
        Sequence number of the first message (a publisher that re-opens its stream goes on
        counting, so a gap in ``seq`` always means a lost message).
    """

    def __init__(self, spec: StreamSpec, stream: str, shape: tuple[int, ...], dtype: np.dtype, seq: int = 0):
        self.spec = spec
        self.stream = stream
        self.seq = seq
        self._n = spec.size if spec.mode == "batch" else 1
        self._buf = np.zeros((self._n, *shape), dtype=dtype)
        self._stamps = np.zeros((self._n, 4), np.int64)  # cnt, write time, source cnt, source time
        self._fill = 0
        self._last_cnt = -1  # last frame put into the buffer
        self._last_sent = None  # last frame counter sent (None: nothing sent yet)
        self.frames_sent = 0
        self.gaps = 0  # frames of the stream skipped (not sent in batch mode)

    @property
    def row(self) -> np.ndarray:
        """The buffer row the next frame is to be read into (no allocation)."""
        return self._buf[self._fill]

    @property
    def free_rows(self) -> np.ndarray:
        """The rows not yet filled, for `Stream.read_history` (at least one)."""
        return self._buf[self._fill:]

    @property
    def free_stamps(self) -> np.ndarray:
        """The stamp rows matching `free_rows`."""
        return self._stamps[self._fill:]

    @property
    def filled(self) -> int:
        """Frames waiting in the buffer."""
        return self._fill

    def wants(self, cnt: int) -> bool:
        """Decimate mode: True when frame `cnt` is one to send (cnt a multiple of N, or overdue)."""
        if self.spec.mode == "batch":
            return True
        if self._last_sent is None:
            return True
        return cnt >= self._last_sent - self._last_sent % self.spec.size + self.spec.size

    def push(self, cnt: int, time_ns: int, source_cnt: int) -> list[bytes]:
        """Account for the frame just read into `row`; return the messages now complete.

        Frames older than or equal to the last one are ignored (a spurious wake-up reads the same
        frame again). In batch mode, a frame that does not follow the previous one ends the batch.
        """
        if cnt <= self._last_cnt:
            return []
        self._stamps[self._fill, :3] = (cnt, time_ns, source_cnt)
        return self.commit(cnt, 1)

    def commit(self, first: int, count: int) -> list[bytes]:
        """Account for frames ``first .. first + count - 1`` just put into `free_rows` and `free_stamps`.

        Returns the messages now complete. Frames that do not follow the buffered ones (the ones
        between were lost) first end the batch, so a message never hides a gap.
        """
        out: list[bytes] = []
        if count <= 0:
            return out
        if self._fill and first != self._last_cnt + 1:
            f = self._fill
            rows, stamps = self._buf[f:f + count].copy(), self._stamps[f:f + count].copy()
            out.append(self._flush())
            self._buf[:count], self._stamps[:count] = rows, stamps
        self._fill += count
        self._last_cnt = first + count - 1
        if self._fill == self._n:
            out.append(self._flush())
        return out

    def flush(self) -> list[bytes]:
        """Send whatever is buffered (stream ending, gateway stopping)."""
        return [self._flush()] if self._fill else []

    def _gap(self, first_cnt: int) -> int | None:
        if self._last_sent is None:
            return None
        step = 1 if self.spec.mode == "batch" else self.spec.size
        expected = self._last_sent - self._last_sent % step + step if step > 1 else self._last_sent + 1
        return max(0, (first_cnt - expected) // step if step > 1 else first_cnt - expected)

    def _flush(self) -> bytes:
        n = self._fill
        cnt, t0, src = (int(v) for v in self._stamps[0, :3])
        gap = self._gap(cnt)
        header = {
            "stream": self.stream, "name": self.spec.name, "mode": self.spec.mode, "seq": self.seq,
            "first_cnt": cnt, "step": 1, "first_time_ns": t0, "last_time_ns": int(self._stamps[n - 1, 1]),
            "first_source_cnt": src, "gap": gap,
        }
        msg = streamcodec.encode(header, self._buf[:n])
        self.seq += 1
        self.frames_sent += n
        self.gaps += gap or 0
        self._last_sent = self._last_cnt
        self._fill = 0
        return msg

    def reset(self) -> None:
        """Forget the stream's counters (the stream was re-created: its counter restarts)."""
        self._fill = 0
        self._last_cnt = -1
        self._last_sent = None
