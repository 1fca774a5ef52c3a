"""Protocols the service can run: the shipped library (read-only) and the operator's own files.

User protocols live in ``<data_dir>/protocols/<name>.yaml``; names follow the schema's
``metadata.name`` pattern, so a name can never reach outside that folder. Every write is validated
(structure, trial values and rig limits) before the file is replaced atomically.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import hilctl.protocols
from hilctl.protocols.plan import Schedule, describe_step, plan_protocol
from hilctl.protocols.schema import LoadedProtocol, ProtocolError, parse_protocol

LIBRARY_DIR = Path(hilctl.protocols.__file__).resolve().parent / "library"


class ProtocolNotFound(KeyError):
    pass


class ProtocolReadOnly(Exception):
    pass


class ProtocolExists(Exception):
    pass


@dataclass(frozen=True)
class StoredProtocol:
    name: str
    source: Literal["library", "user"]
    text: str
    loaded: LoadedProtocol
    schedule: Schedule

    def summary(self) -> dict:
        meta = self.loaded.protocol.metadata
        return {"name": self.name, "version": meta.version, "description": meta.description,
                "source": self.source, "sha256": self.loaded.sha256,
                "trials": self.schedule.count("trial"),
                "total_duration_s": self.schedule.total_duration_s}

    def detail(self) -> dict:
        return {**self.summary(), "yaml": self.text,
                "protocol": self.loaded.protocol.model_dump(mode="json", exclude_none=True),
                "steps": [f"{s.index}: {s.kind} {describe_step(s)}".rstrip()
                          for s in self.schedule.steps]}


class ProtocolStore:
    def __init__(self, user_dir: Path, library_dir: Path = LIBRARY_DIR) -> None:
        self.user_dir = user_dir
        self.library_dir = library_dir
        user_dir.mkdir(parents=True, exist_ok=True)
        # parsing and planning a protocol takes milliseconds: keep each until its file changes
        self._cache: dict[Path, tuple[tuple[int, int], StoredProtocol]] = {}

    def _path(self, name: str) -> tuple[Path, Literal["library", "user"]] | None:
        for folder, source in ((self.library_dir, "library"), (self.user_dir, "user")):
            path = folder / f"{name}.yaml"
            if path.is_file():
                return path, source  # type: ignore[return-value]
        return None

    def names(self) -> list[str]:
        found = {p.stem for folder in (self.library_dir, self.user_dir)
                 for p in folder.glob("*.yaml")}
        return sorted(found)

    def get(self, name: str) -> StoredProtocol:
        found = self._path(name)
        if found is None:
            raise ProtocolNotFound(name)
        path, source = found
        st = path.stat()
        key = (st.st_mtime_ns, st.st_size)
        cached = self._cache.get(path)
        if cached is not None and cached[0] == key:
            return cached[1]
        stored = self._validated(name, _text_of(path, name), source, path)
        self._cache[path] = (key, stored)
        return stored

    def list(self) -> list[StoredProtocol]:
        out = []
        for name in self.names():
            try:
                out.append(self.get(name))
            except ProtocolError:
                continue  # a hand-edited file that no longer validates is not offered
        return out

    def save(self, text: str, name: str | None = None, *, create: bool) -> StoredProtocol:
        """Validate and write; ``name`` (PUT) must match the file's ``metadata.name``."""
        stored = self._validated(name, text, "user", None)
        existing = self._path(stored.name)
        if existing is not None and existing[1] == "library":
            raise ProtocolReadOnly(f"{stored.name} is a shipped protocol: save it under "
                                   "another metadata.name")
        if create and existing is not None:
            raise ProtocolExists(f"protocol {stored.name} exists: PUT /protocols/{stored.name} "
                                 "replaces it")
        fd, tmp = tempfile.mkstemp(dir=self.user_dir, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, self.user_dir / f"{stored.name}.yaml")
        return stored

    def delete(self, name: str) -> None:
        found = self._path(name)
        if found is None:
            raise ProtocolNotFound(name)
        if found[1] == "library":
            raise ProtocolReadOnly(f"{name} is a shipped protocol and cannot be deleted")
        found[0].unlink()

    @staticmethod
    def _validated(name: str | None, text: str, source: Literal["library", "user"],
                   path: Path | None) -> StoredProtocol:
        loaded = parse_protocol(text, source=name or "body.yaml", path=path)
        file_name = loaded.protocol.metadata.name
        if name is not None and file_name != name:
            raise ProtocolError(name, [f"metadata.name: must be {name!r} (the name in the URL), "
                                       f"got {file_name!r}"])
        return StoredProtocol(file_name, source, text, loaded, plan_protocol(loaded))


def _text_of(path: Path, name: str) -> str:
    """A stored file's text; a hand-edited file that is not UTF-8 is refused like any invalid one
    (it was a UnicodeDecodeError: a 500, and ``GET /protocols`` failed with it)."""
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(name, [f"(file): not UTF-8 text (byte 0x{raw[exc.start]:02x} at "
                                   f"offset {exc.start})"]) from None
