"""On-disk datasets: layout, ids, manifest, content fingerprint, verify, atomic writes, locks.

A dataset root holds dataset folders ``<name>-v<N>/`` (complete: they carry a
``manifest.json``), interrupted builds ``.<name>-v<N>.partial/`` and lock
files ``.<name>.lock``. A dataset folder::

    manifest.json     id, generator config, seeds, package versions, sha256 per file, fingerprint
    README.md         dataset card (YAML front matter with `configs:` for datasets.load_dataset)
    data/steps-<split>.parquet    per-step rows, one row group per batch
    data/batches-<split>.parquet  per-batch table
    trajectories.png  typical trajectories
    raman.h5          optional spectra

Ids are ``pensim/<name>-v<N>``; ``pensim/<name>`` means its latest version.
The fingerprint hashes the data itself (column names, types and values in a
fixed order), not the file encoding, so one config gives one fingerprint
wherever it is built.
"""
from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

NAMESPACE = "pensim"
MANIFEST = "manifest.json"
SPLITS = ("train", "validation", "test")
_NAME_RE = re.compile(r"[a-z0-9][a-z0-9_.-]{0,63}")
_DIR_RE = re.compile(r"(?P<name>[a-z0-9][a-z0-9_.-]*)-v(?P<version>[1-9][0-9]*)")
_PARTIAL_RE = re.compile(r"\.(?P<name>[a-z0-9][a-z0-9_.-]*)-v(?P<version>[1-9][0-9]*)\.partial")
_LOCK_RE = re.compile(r"\.[a-z0-9][a-z0-9_.-]*\.lock")
ENV_HOME = "PENDATA_HOME"
_UMASK = os.umask(0)
os.umask(_UMASK)


class StoreError(Exception):
    """A dataset or root that cannot be used; the message names it."""


class LockedError(StoreError):
    """Another process holds the lock of a dataset name."""


def default_root() -> Path:
    """``$PENDATA_HOME`` if set, else ``./datasets``."""
    return Path(os.environ.get(ENV_HOME) or "datasets")


def check_name(name: str) -> str:
    """A dataset name: lower-case letters, digits, '_', '.', '-'."""
    if not _NAME_RE.fullmatch(name) or re.search(r"-v\d+$", name):
        raise StoreError(f"dataset name {name!r} must be lower-case letters, digits, '_', '.' or '-' "
                         "(at most 64, not ending in -v<N>)")
    return name


def dataset_id(name: str, version: int) -> str:
    """The id of a version of a named dataset."""
    return f"{NAMESPACE}/{name}-v{version}"


# ---------------------------------------------------------------- roots
def check_root(root: Path, create: bool) -> Path:
    """Validate a dataset root (and create it when asked); return it."""
    if root.exists() and not root.is_dir():
        raise StoreError(f"root {root} is a file, not a folder")
    if (root / MANIFEST).exists():
        raise StoreError(f"root {root} is itself a dataset folder; give the folder that holds datasets")
    if root.is_dir():
        for entry in root.iterdir():
            if _DIR_RE.fullmatch(entry.name) and entry.is_dir() and (entry / MANIFEST).exists():
                continue
            if _PARTIAL_RE.fullmatch(entry.name) and entry.is_dir():
                continue
            if _LOCK_RE.fullmatch(entry.name) and entry.is_file():
                continue
            raise StoreError(f"root {root} holds {entry.name!r}, which is not a pendata dataset; "
                             "use an empty folder or a dataset root")
    if create:
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"root {root}: cannot create it ({exc.strerror})") from None
    if root.is_dir() and not os.access(root, os.W_OK | os.X_OK):
        raise StoreError(f"root {root} is not writable")
    return root


@dataclass(frozen=True)
class Entry:
    """A dataset folder under a root."""

    name: str
    version: int
    path: Path
    complete: bool

    @property
    def id(self) -> str:
        return dataset_id(self.name, self.version)


def _scan(root: Path) -> list[Entry]:
    out = []
    if not root.is_dir():
        return out
    for entry in root.iterdir():
        m = _DIR_RE.fullmatch(entry.name)
        if m and entry.is_dir() and (entry / MANIFEST).exists():
            out.append(Entry(m["name"], int(m["version"]), entry, True))
            continue
        m = _PARTIAL_RE.fullmatch(entry.name)
        if m and entry.is_dir():
            out.append(Entry(m["name"], int(m["version"]), entry, False))
    return sorted(out, key=lambda e: (e.name, e.version, e.complete))


def entries(root: Path) -> list[Entry]:
    """Dataset folders (complete and interrupted) under a root, by name and version.

    A partial beside the complete folder of its own version is a finished build's
    leftover (killed between the final rename and the clean-up), not an interrupted
    build: it is not listed (``leftovers`` names it; the next build removes it).
    """
    found = _scan(root)
    done = {(e.name, e.version) for e in found if e.complete}
    return [e for e in found if e.complete or (e.name, e.version) not in done]


def leftovers(root: Path, name: str | None = None) -> list[Path]:
    """Partial folders of builds that finished (their complete folder exists): safe to remove."""
    found = _scan(root)
    done = {(e.name, e.version) for e in found if e.complete}
    return [e.path for e in found if not e.complete and (e.name, e.version) in done
            and (name is None or e.name == name)]


def resolve(id_or_path: str | Path, root: str | Path | None = None) -> Path:
    """The folder of a dataset given by id (``pensim/<name>[-v<N>]``) or path."""
    text = str(id_or_path)
    p = Path(text)
    root = None if root is None else Path(root)
    if p.is_dir():
        if not (p / MANIFEST).exists():
            raise StoreError(f"{text} is not a dataset (no {MANIFEST})")
        return p
    m = re.fullmatch(rf"{NAMESPACE}/(?P<name>[a-z0-9][a-z0-9_.-]*?)(?:-v(?P<version>[1-9][0-9]*))?", text)
    if not m:
        raise StoreError(f"{text!r} is neither a dataset folder nor an id like {NAMESPACE}/<name>-v<N>")
    root = root or default_root()
    found = [e for e in entries(root) if e.complete and e.name == m["name"]]
    if m["version"]:
        found = [e for e in found if e.version == int(m["version"])]
    if not found:
        hint = "" if any(e.complete for e in entries(root)) else " (build one with `pendata generate --batches 100`)"
        raise StoreError(f"no dataset {text} under {root}{hint}")
    return found[-1].path


# ---------------------------------------------------------------- hashing
def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


class Fingerprint:
    """Streaming content hash: table columns by name, type and value bytes, in order."""

    def __init__(self) -> None:
        self._h = hashlib.sha256(b"pendata-fingerprint-v1")

    def add_table(self, label: str, table) -> None:
        """Hash an Arrow table's content (not its file encoding)."""
        self._h.update(f"table:{label}:{table.num_rows}".encode())
        for name in table.column_names:
            col = table.column(name)
            self._h.update(f"col:{name}:{col.type}".encode())
            if col.type in ("string", "large_string", "bool"):
                self._h.update(json.dumps(col.to_pylist()).encode())
            else:
                values = col.to_numpy()
                self._h.update(np.ascontiguousarray(values, dtype=values.dtype.newbyteorder("<")).tobytes())

    def add_array(self, label: str, arr: np.ndarray) -> None:
        """Hash an array (e.g. spectra) by shape, type and bytes."""
        a = np.ascontiguousarray(arr)
        self._h.update(f"array:{label}:{a.shape}:{a.dtype.str}".encode())
        self._h.update(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes())

    def hexdigest(self) -> str:
        return self._h.hexdigest()


# ---------------------------------------------------------------- manifest
def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def write_manifest(folder: Path, manifest: dict) -> None:
    """Write manifest.json with a self-hash, so a flipped byte in it is detected too."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    body["manifest_sha256"] = hashlib.sha256(_canonical(body)).hexdigest()
    with atomic_path(folder / MANIFEST) as tmp:
        tmp.write_text(json.dumps(body, indent=2, sort_keys=True) + "\n")


def read_manifest(folder: Path) -> dict:
    """Read and self-check manifest.json."""
    path = folder / MANIFEST
    try:
        body = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        raise StoreError(f"{path}: manifest is missing or corrupt") from None
    if not isinstance(body, dict) or "manifest_sha256" not in body:
        raise StoreError(f"{path}: manifest is corrupt")
    claimed = body.pop("manifest_sha256")
    if hashlib.sha256(_canonical(body)).hexdigest() != claimed:
        raise StoreError(f"{path}: manifest is corrupt (its self-hash does not match)")
    return body


def verify(folder: Path) -> dict:
    """Re-hash every file against the manifest, then recompute the content fingerprint from the files
    and compare it with the manifest's; raise naming the first mismatch.

    The fingerprint check catches what file hashes alone cannot: data changed and
    the manifest's hashes (and self-hash) rewritten to match.
    """
    folder = Path(folder)
    manifest = read_manifest(folder)
    files = manifest.get("files", {})
    for rel in sorted(files):
        path = folder / rel
        if not path.is_file():
            raise StoreError(f"{path}: missing")
        if sha256_file(path) != files[rel]:
            raise StoreError(f"{path}: sha256 does not match the manifest")
    listed = set(files) | {MANIFEST}
    extra = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()
                   and str(p.relative_to(folder)) not in listed)
    if extra:
        raise StoreError(f"{folder / extra[0]}: not listed in the manifest")
    recorded = manifest.get("fingerprint")
    actual = content_fingerprint(folder, manifest)
    if actual != recorded:
        raise StoreError(f"{folder}: the content fingerprint of its files ({actual[:16]}...) does not match the "
                         f"manifest's ({str(recorded)[:16]}...): the data changed after the build")
    return manifest


@functools.cache
def source_fingerprint(*packages: str) -> str:
    """A short hash of the Python source of the importable ``packages`` (every ``.py`` file, by path and content):
    the code a cached result ran, so that a cache can tell a result of other code. Any edit changes it, comments
    included."""
    import importlib.util

    h = hashlib.sha256()
    for pkg in packages:
        root = Path(importlib.util.find_spec(pkg).origin).parent
        for f in sorted(root.rglob("*.py")):
            h.update(f"{pkg}/{f.relative_to(root).as_posix()}\0".encode())
            h.update(f.read_bytes())
            h.update(b"\0")
    return h.hexdigest()[:16]


def content_fingerprint(folder: Path, manifest: dict | None = None) -> str:
    """The content fingerprint recomputed from a dataset's files, in the order the build hashed them:
    each batch's step rows (in the manifest's batch order), each split's per-batch table, the spectra."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    folder = Path(folder)
    manifest = read_manifest(folder) if manifest is None else manifest
    files = manifest.get("files", {})
    fp = Fingerprint()
    try:
        groups: dict[int, list] = {}            # batch -> its row groups, (file, index), in file order
        for split in SPLITS:
            rel = f"data/steps-{split}.parquet"
            if rel in files:
                pf = pq.ParquetFile(folder / rel)
                for i in range(pf.num_row_groups):
                    for b in dict.fromkeys(pf.read_row_group(i, columns=["batch"]).column("batch").to_pylist()):
                        groups.setdefault(int(b), []).append((pf, i))
        for b in manifest.get("seeds", []):
            if b not in groups:
                raise StoreError(f"{folder}: no step rows of batch {b}, which the manifest lists")
            parts = [pf.read_row_group(i) for pf, i in groups.pop(b)]
            rows = pa.concat_tables(parts) if len(parts) > 1 else parts[0]
            if len(parts) > 1 or len(set(rows.column("batch").to_pylist())) > 1:
                rows = rows.filter(pa.array(np.asarray(rows.column("batch")) == b))
            fp.add_table(f"steps/{b}", rows)
        if groups:
            raise StoreError(f"{folder}: step rows of batch {next(iter(groups))}, which the manifest does not list")
        tables = {s: pq.read_table(folder / f"data/batches-{s}.parquet") for s in SPLITS
                  if f"data/batches-{s}.parquet" in files}
        schema = next(iter(tables.values())).schema if tables else None
        for split in SPLITS:
            if split in tables:
                fp.add_table(f"batches/{split}", tables[split])
            elif schema is not None:
                fp.add_table(f"batches/{split}", schema.empty_table())
        if "raman.h5" in files:
            import h5py

            with h5py.File(folder / "raman.h5", "r") as h5:
                inten, ids = h5["intensity"], h5["batch"][:]
                for i, b in enumerate(ids):
                    fp.add_array(f"raman/{int(b)}", inten[i])
    except (OSError, KeyError, ValueError, pa.ArrowException) as exc:
        raise StoreError(f"{folder}: cannot recompute the content fingerprint "
                         f"({' '.join(str(exc).split()) or type(exc).__name__})") from None
    return fp.hexdigest()


def checked_sha256(folder: Path, rel: str, manifest: dict) -> str:
    """The sha256 of one of a dataset's files, refused (StoreError) unless it is the manifest's."""
    path = Path(folder) / rel
    want = manifest.get("files", {}).get(rel)
    if want is None:
        raise StoreError(f"{path}: not listed in the manifest")
    try:
        got = sha256_file(path)
    except OSError as exc:
        raise StoreError(f"{path}: unreadable ({exc.strerror or exc})") from None
    if got != want:
        raise StoreError(f"{path}: sha256 does not match the manifest (changed after the build; "
                         "pendata verify checks the whole dataset)")
    return got


def read_checked(folder: Path, rel: str, manifest: dict) -> bytes:
    """A dataset file's bytes, refused (StoreError) unless their sha256 is the manifest's: the bytes
    returned are the bytes checked."""
    path = Path(folder) / rel
    want = manifest.get("files", {}).get(rel)
    if want is None:
        raise StoreError(f"{path}: not listed in the manifest")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise StoreError(f"{path}: unreadable ({exc.strerror or exc})") from None
    if hashlib.sha256(data).hexdigest() != want:
        raise StoreError(f"{path}: sha256 does not match the manifest (changed after the build; "
                         "pendata verify checks the whole dataset)")
    return data


def folder_size(folder: Path) -> int:
    """Bytes in a folder."""
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


# ---------------------------------------------------------------- atomic writes and locks
def check_writable(target: str | Path, folder: bool = False) -> None:
    """Refuse (StoreError), before any work, an output that cannot be written.

    A file needs its folder to exist; a folder output (``folder``) may create
    the missing folders above it. Write access is probed by creating a file,
    so read-only mounts and immutable folders are caught too.
    """
    target = Path(target)
    if target.is_dir() and not folder:
        raise StoreError(f"{target} is a folder")
    if target.exists() and folder and not target.is_dir():
        raise StoreError(f"{target} is a file")
    probe = target.parent
    if folder:
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
    if not probe.is_dir():
        raise StoreError(f"{target}: folder {probe} does not exist" if not probe.exists() else
                         f"{target}: {probe} is not a folder")
    try:
        tempfile.TemporaryFile(dir=probe).close()
    except OSError as exc:
        raise StoreError(f"{target}: cannot write in {probe} ({exc.strerror or exc})") from None


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success fsync it and rename it into place.

    On any error the temporary file is removed and ``target`` is left as it was.
    """
    with atomic_paths(target) as (tmp,):
        yield tmp


@contextlib.contextmanager
def atomic_paths(*targets: str | Path) -> Iterator[list[Path]]:
    """Temporary paths beside several files written together; on success all are fsynced and renamed
    into place in the order given, or none is: a failure among the renames removes the ones placed.

    On any error every temporary file is removed.
    """
    targets = [Path(t) for t in targets]
    tmps: list[Path] = []
    placed: list[Path] = []
    try:
        for target in targets:
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent)
            os.close(fd)
            tmps.append(Path(tmp))
            os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual mode
        yield tmps
        for tmp in tmps:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        for tmp, target in zip(tmps, targets):
            os.replace(tmp, target)
            placed.append(target)
        for parent in dict.fromkeys(t.parent for t in targets):
            fsync_dir(parent)
    except BaseException:
        for path in (*placed, *tmps):
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
        raise


def is_disk_full(exc: BaseException) -> bool:
    """Whether an error is the file system running out of space (or quota)."""
    import errno

    return isinstance(exc, OSError) and (exc.errno in (errno.ENOSPC, errno.EDQUOT)
                                         or "No space left on device" in str(exc))


#: room kept free beyond an HDF5 write (its metadata, flushed on close)
SPACE_MARGIN = 16 << 20


def ensure_space(path: str | Path, nbytes: int) -> None:
    """Raise ENOSPC (an OSError, before any byte is written) unless the file system of ``path`` has room
    for ``nbytes`` more and a margin.

    For HDF5 writes: on a real full disk HDF5 corrupts its own state, floods stderr
    from its destructors and can crash the interpreter, so its writers ask first
    (with the uncompressed size, an upper bound).
    """
    import errno

    st = os.statvfs(Path(path).parent)
    free = st.f_bavail * st.f_frsize
    if free < nbytes + SPACE_MARGIN:
        raise OSError(errno.ENOSPC, f"No space left on device ({free / 1e6:.0f} MB free in {Path(path).parent}, "
                                    f"{(nbytes + SPACE_MARGIN) / 1e6:.0f} MB needed)")


def discard_writer(writer) -> None:
    """Close a Parquet writer whose file is being abandoned, quietly: on a full disk closing fails too,
    and a writer left open would report it again, as a traceback, when it is garbage-collected."""
    try:
        writer.close()
    except Exception:
        writer.is_open = False
        with contextlib.suppress(Exception):
            if getattr(writer, "file_handle", None) is not None:
                writer.file_handle.close()


#: the key of config.json that holds the sha256 of model.safetensors (written by ``write_checkpoint_config``)
WEIGHTS_SHA256 = "weights_sha256"
_SHA_RE = re.compile(r"[0-9a-f]{64}")


def write_checkpoint_config(folder: str | Path, config_json: str) -> None:
    """config.json of a checkpoint, its ``weights_sha256`` the hash of the model.safetensors already written
    beside it (``read_checkpoint`` checks it)."""
    folder = Path(folder)
    body = json.loads(config_json)
    body[WEIGHTS_SHA256] = sha256_file(folder / "model.safetensors")
    with atomic_path(folder / "config.json") as tmp:
        tmp.write_text(json.dumps(body, indent=2, sort_keys=True) + "\n")


def seal_checkpoint(folder: str | Path) -> str:
    """Record the sha256 of a checkpoint's current model.safetensors in its config.json (the weights are
    not touched): for checkpoints saved before weights were hashed, whose weights you trust."""
    folder = Path(folder)
    write_checkpoint_config(folder, (folder / "config.json").read_text())
    return json.loads((folder / "config.json").read_text())[WEIGHTS_SHA256]


def read_checkpoint(folder: str | Path, parse, error: type[Exception], what: str = "checkpoint"):
    """(config, tensors) of a checkpoint folder: config.json through ``parse``, its schema version checked,
    model.safetensors checked against the config's ``weights_sha256`` and read from the very bytes hashed
    (never executes code), every tensor finite; anything unusable raises ``error`` with a one-line message."""
    from safetensors import SafetensorError
    from safetensors.torch import load as load_bytes

    from .schema import SCHEMA_VERSION

    folder = Path(folder)
    if not folder.is_dir():
        raise error(f"{folder}: no such {what} folder")
    try:
        body = json.loads((folder / "config.json").read_text())
        if not isinstance(body, dict):
            raise TypeError("not a JSON object")
        claimed = body.pop(WEIGHTS_SHA256, None)
        config = parse(json.dumps(body))
    except FileNotFoundError:
        raise error(f"{folder}: no config.json (not a {what})") from None
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, KeyError) as exc:
        raise error(f"{folder}/config.json: corrupt or not a {what}'s config ({exc})") from None
    except error as exc:             # the config's own checks: a value no model can be built with
        raise error(f"{folder}/config.json: {exc}") from None
    except OSError as exc:
        raise error(f"{folder}/config.json: unreadable ({exc.strerror or exc})") from None
    if config.schema_version != SCHEMA_VERSION:
        raise error(f"{folder}: schema version {config.schema_version}, this pendata reads {SCHEMA_VERSION}")
    if claimed is None:
        raise error(f"{folder}/config.json: no {WEIGHTS_SHA256} (saved before weights were hashed); save it "
                    f"again, or, if you trust its weights, record their hash with "
                    f"pendata.store.seal_checkpoint('{folder}')")
    if not isinstance(claimed, str) or not _SHA_RE.fullmatch(claimed):
        raise error(f"{folder}/config.json: {WEIGHTS_SHA256} must be a sha256 in hex (got {claimed!r})")
    try:
        data = (folder / "model.safetensors").read_bytes()
    except FileNotFoundError:
        raise error(f"{folder}: no model.safetensors") from None
    except OSError as exc:
        raise error(f"{folder}/model.safetensors: unreadable ({exc.strerror or exc})") from None
    try:                             # parsing first: a truncated file is "corrupt", not merely changed
        tensors = load_bytes(data)
    except (SafetensorError, OSError, ValueError) as exc:
        raise error(f"{folder}/model.safetensors: corrupt ({' '.join(str(exc).split())})") from None
    if hashlib.sha256(data).hexdigest() != claimed:
        raise error(f"{folder}/model.safetensors: sha256 does not match config.json's {WEIGHTS_SHA256} "
                    "(the weights changed after saving)")
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(t.isfinite().all()):
            raise error(f"{folder}/model.safetensors: weights are not finite ({name} holds NaN or inf)")
    return config, tensors


@contextlib.contextmanager
def atomic_folder(target: str | Path, replace: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``target``; on success fsync it and rename it into place.

    ``target`` must be absent or empty unless ``replace``; on any error the
    temporary folder is removed and ``target`` is left as it was.
    """
    target = Path(target)
    if target.exists() and (not target.is_dir() or (not replace and any(target.iterdir()))):
        raise FileExistsError(f"{target}: exists and is not an empty folder")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
    try:
        yield tmp
        fsync_tree(tmp)
        old = None
        if target.exists():                # moved aside, not deleted, until the new folder is in place
            old = target.with_name(f".{target.name}.{os.getpid()}.old")
            os.rename(target, old)
        try:
            os.rename(tmp, target)
        except BaseException:
            if old is not None:
                os.rename(old, target)
            raise
        fsync_dir(target.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def fsync_dir(path: Path) -> None:
    """fsync a directory (so a rename inside it is durable)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(folder: Path) -> None:
    """fsync every file and folder under ``folder``."""
    for p in folder.rglob("*"):
        if p.is_file():
            with open(p, "rb") as fh:
                os.fsync(fh.fileno())
    for d in [folder, *[p for p in folder.rglob("*") if p.is_dir()]]:
        fsync_dir(d)


@contextlib.contextmanager
def name_lock(root: Path, name: str) -> Iterator[None]:
    """Hold the exclusive lock of a dataset name under a root (non-blocking)."""
    path = root / f".{name}.lock"
    fh = open(path, "a+")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            raise LockedError(f"another `pendata generate` is writing {NAMESPACE}/{name} under {root} "
                              f"(lock held by {holder}); wait for it to finish") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}")
        fh.flush()
        yield
    finally:
        fh.close()


def file_table(folder: Path, rels: Iterable[str]) -> dict[str, str]:
    """sha256 of the given files of a folder."""
    return {rel: sha256_file(folder / rel) for rel in sorted(rels)}
