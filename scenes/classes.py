"""`ClassMap`: the semantic classes, their ids, colours and the ignore index."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from scenes.errors import DataFormatError, MissingFileError

IGNORE_INDEX = 255

#: The paper's nine classes (Sec. "A* Planning"), in id order.
PAPER_CLASSES: tuple[str, ...] = (
    "background", "water", "barrier", "vehicle", "person", "animal", "rock", "bench", "tree",
)

_PAPER_COLOURS: tuple[tuple[int, int, int], ...] = (
    (128, 128, 128),  # background / traversable ground
    (30, 100, 230),   # water
    (230, 50, 50),    # barrier
    (250, 170, 30),   # vehicle
    (220, 20, 160),   # person
    (160, 80, 30),    # animal
    (110, 110, 60),   # rock
    (190, 150, 255),  # bench
    (20, 140, 40),    # tree
)


@dataclass(frozen=True)
class ClassMap:
    """Ordered class names (id = position), RGB colours and the ignore index.

    ``names[0]`` is the background class: pixels covered by no annotation shape.
    """

    names: tuple[str, ...] = PAPER_CLASSES
    colours: tuple[tuple[int, int, int], ...] = _PAPER_COLOURS
    ignore_index: int = IGNORE_INDEX

    def __post_init__(self) -> None:
        names = tuple(self.names)
        if len(names) == 0 or len(set(names)) != len(names):
            raise DataFormatError(f"class names must be non-empty and unique, got {names}.")
        if len(names) >= self.ignore_index:
            raise DataFormatError(f"{len(names)} classes collide with ignore index {self.ignore_index}.")
        colours = tuple(tuple(int(v) for v in c) for c in self.colours)
        if len(colours) < len(names):
            rng = np.random.default_rng(len(names))
            extra = rng.integers(0, 256, size=(len(names) - len(colours), 3))
            colours = colours + tuple(tuple(int(v) for v in c) for c in extra)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "colours", colours[: len(names)])

    @classmethod
    def paper(cls) -> ClassMap:
        return cls()

    @classmethod
    def from_file(cls, path: str | Path) -> ClassMap:
        """Read a labels file: one class name per line (optionally ``name R G B``); line 1 = id 0.

        Blank lines and lines starting with ``#`` are skipped. LabelMe's ``__ignore__``
        convention is honoured by skipping that name.
        """
        path = Path(path)
        if not path.is_file():
            raise MissingFileError(path, "class labels file", "pass a text file with one class per line")
        names: list[str] = []
        colours: list[tuple[int, int, int]] = []
        for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            line = raw.strip()
            if not line or line.startswith("#") or line == "__ignore__":
                continue
            parts = line.split()
            if len(parts) == 4:
                try:
                    colours.append((int(parts[1]), int(parts[2]), int(parts[3])))
                except ValueError:
                    raise DataFormatError(f"bad colour in {line!r}.", path=path, line=lineno,
                                          fix="write 'name R G B' with integers 0-255") from None
            elif len(parts) != 1:
                raise DataFormatError(f"expected 'name' or 'name R G B', got {line!r}.", path=path,
                                      line=lineno)
            names.append(parts[0])
        if len(colours) not in (0, len(names)):
            raise DataFormatError("give a colour for every class or for none.", path=path)
        return cls(tuple(names), tuple(colours) if colours else _PAPER_COLOURS)

    def __len__(self) -> int:
        return len(self.names)

    def id_of(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise DataFormatError(f"unknown class {name!r}; known: {', '.join(self.names)}.") from None

    def palette(self) -> NDArray[np.uint8]:
        """(256, 3) uint8 lookup table: class id -> RGB; the ignore index is black."""
        lut = np.zeros((256, 3), dtype=np.uint8)
        lut[: len(self.names)] = np.asarray(self.colours, dtype=np.uint8)
        return lut

    def colorize(self, mask: NDArray[np.integer]) -> NDArray[np.uint8]:
        """(H, W) class ids -> (H, W, 3) uint8 RGB."""
        return self.palette()[np.asarray(mask, dtype=np.int64).clip(0, 255)]
