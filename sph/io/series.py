"""Indices of a frame series: a ParaView ``.pvd`` collection and a ``.vtu.series`` JSON file.

Both carry the simulated time of each frame and are rewritten atomically after every frame, so that at any
moment they list exactly the frames that are complete on disk. They list the same frames; the reader takes the
``.vtu.series`` file (its times are written with every digit) and falls back to the ``.pvd``.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ElementTree
from pathlib import Path
from xml.sax.saxutils import quoteattr

from .atomic import write_text_atomic


class SeriesIndex:
    """The frames written so far, as (file name relative to the run folder, simulated time in s)."""

    def __init__(self, directory: str | Path, stem: str):
        self.directory = Path(directory)
        self.stem = stem
        self.frames: list[tuple[str, float]] = []

    @property
    def pvd_path(self) -> Path:
        return self.directory / f"{self.stem}.pvd"

    @property
    def series_path(self) -> Path:
        return self.directory / f"{self.stem}.vtu.series"

    def add(self, file_name: str, time: float) -> None:
        self.frames.append((file_name, float(time)))
        self.write()

    def truncate(self, count: int) -> None:
        """Keep the first ``count`` frames (for a resumed run)."""
        del self.frames[count:]
        self.write()

    def write(self) -> None:
        datasets = "\n".join(
            f'    <DataSet timestep="{time!r}" group="" part="0" file={quoteattr(name)}/>'
            for name, time in self.frames
        )
        pvd = ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
               f"  <Collection>\n{datasets}\n  </Collection>\n</VTKFile>\n")
        write_text_atomic(self.pvd_path, pvd)
        series = {"file-series-version": "1.0",
                  "files": [{"name": name, "time": time} for name, time in self.frames]}
        write_text_atomic(self.series_path, json.dumps(series, indent=1) + "\n")

    @classmethod
    def read(cls, directory: str | Path, stem: str) -> "SeriesIndex | None":
        """The index as written: from the ``.vtu.series`` file, else from the ``.pvd``; None where neither
        exists. A file that is not such an index raises ValueError naming it."""
        index = cls(directory, stem)
        if index.series_path.is_file():
            path = index.series_path
            try:
                files = json.loads(path.read_text(encoding="utf-8"))["files"]
                index.frames = [(str(f["name"]), float(f["time"])) for f in files]
            except (OSError, ValueError, KeyError, TypeError) as error:
                raise ValueError(f"cannot read the frame index {path}: {error!r}") from None
        elif index.pvd_path.is_file():
            path = index.pvd_path
            try:
                root = ElementTree.parse(path).getroot()
                index.frames = [(d.attrib["file"], float(d.attrib["timestep"])) for d in root.iter("DataSet")]
            except (OSError, ElementTree.ParseError, KeyError, ValueError) as error:
                raise ValueError(f"cannot read the frame index {path}: {error!r}") from None
        else:
            return None
        return index
