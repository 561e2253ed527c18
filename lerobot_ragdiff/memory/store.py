"""PrefMem: the preference memory (paper §IV-C).

An entry is (key q_i, reference to a frame of a LeRobotDataset, observation window, action snippet,
preference p_i). On disk a memory is one folder, pushable as a Hub dataset repo:

    dataset/                the LeRobotDataset the demo entries come from (LeRobot's own format)
    index-<version>/        embeddings.safetensors  keys (N, D) [+ text keys (N, Dt)]
                            snippets.safetensors    windows and action snippets, physical units
                            entries.json            per entry: episode/frame, preference, instruction
                            manifest.json           encoder, dims, dataset revision, counts, checksum
    CURRENT                 the name of the live index folder

Writes build a new `index-<version>/` and then atomically replace `CURRENT` (temp file + rename), so a
crash mid-write leaves the old or the new state and readers never see a half-written index.
"""

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from ..preferences import Preference
from .index import make_index

FORMAT_VERSION = 1
SNIPPET_ACTION = "action"


class PrefMemError(ValueError):
    """A memory that cannot be used: corrupt, mismatched with the policy, or missing."""


@dataclass
class QueryResult:
    scores: np.ndarray  # (B, N) cosine similarities, best first
    indices: np.ndarray  # (B, N) entry indices

    @property
    def top_score(self) -> np.ndarray:
        return self.scores[:, 0]


def _checksum(paths: list[Path]) -> str:
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class PrefMem:
    """In-memory view of a preference memory, with query, the δ update rule and persistence."""

    def __init__(self, embeddings: np.ndarray, snippets: dict[str, np.ndarray], entries: list[dict],
                 manifest: dict, text_embeddings: np.ndarray | None = None, root: Path | None = None,
                 index_kind: str = "auto", faiss_min_entries: int = 20_000):
        n = embeddings.shape[0]
        for key, value in snippets.items():
            if value.shape[0] != n:
                raise PrefMemError(f"Snippet `{key}` has {value.shape[0]} rows but the memory has {n} entries")
        if len(entries) != n:
            raise PrefMemError(f"{len(entries)} annotations for {n} entries")
        self.embeddings = np.ascontiguousarray(embeddings, dtype=np.float32)
        self.text_embeddings = text_embeddings
        self.snippets = snippets
        self.entries = entries
        self.preferences = [Preference.from_dict(e.get("preference", {})) for e in entries]
        self.manifest = manifest
        self.root = Path(root) if root is not None else None
        self._index_kind, self._faiss_min = index_kind, faiss_min_entries
        self._index = make_index(index_kind, self.dim, n, faiss_min_entries)
        if n:
            self._index.add(self.embeddings)
        self._text_index = None

    # --- basic facts -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.embeddings.shape[0]

    @property
    def dim(self) -> int:
        return self.embeddings.shape[1]

    @property
    def index_kind(self) -> str:
        return self._index.kind

    def check_compatible(self, encoder_name: str, fingerprint: str, snippet_shapes: dict[str, tuple]) -> None:
        """Raise a clear error if this memory was built for another encoder or other dimensions."""
        m = self.manifest
        if m.get("encoder") != encoder_name or m.get("encoder_fingerprint") != fingerprint:
            raise PrefMemError(
                f"Memory was built with encoder {m.get('encoder')!r} (fingerprint {m.get('encoder_fingerprint')}), "
                f"but the policy queries it with {encoder_name!r} (fingerprint {fingerprint}); rebuild it with "
                "`lerobot-ragdiff-memory build` for this policy."
            )
        for key, shape in snippet_shapes.items():
            have = self.snippets.get(key)
            if have is not None and tuple(have.shape[2:]) != tuple(shape):
                raise PrefMemError(f"Memory snippets `{key}` have per-step shape {tuple(have.shape[2:])}, "
                                   f"the policy expects {tuple(shape)}")

    # --- retrieval ---------------------------------------------------------------------------------
    def query(self, keys: np.ndarray, top_n: int = 1) -> QueryResult:
        keys = np.atleast_2d(np.asarray(keys, dtype=np.float32))
        if keys.shape[1] != self.dim:
            raise PrefMemError(f"Query keys have dim {keys.shape[1]}, the memory's keys have dim {self.dim}")
        if len(self) == 0:
            raise PrefMemError("The memory is empty")
        scores, idx = self._index.search(keys, top_n)
        return QueryResult(np.asarray(scores), np.asarray(idx))

    def query_text(self, text_keys: np.ndarray, top_n: int = 1) -> QueryResult:
        """Language retrieval: against text keys of the entries' instructions, or, for image-text
        encoders (CLIP/SigLIP), against the image keys themselves."""
        text_keys = np.atleast_2d(np.asarray(text_keys, dtype=np.float32))
        if self.text_embeddings is not None and self.text_embeddings.shape[1] == text_keys.shape[1]:
            if self._text_index is None:
                self._text_index = make_index("exact", self.text_embeddings.shape[1], len(self), self._faiss_min)
                self._text_index.add(self.text_embeddings)
            scores, idx = self._text_index.search(text_keys, top_n)
            return QueryResult(np.asarray(scores), np.asarray(idx))
        if text_keys.shape[1] == self.dim:
            return self.query(text_keys, top_n)
        raise PrefMemError("This memory has no text keys of that dimension: build it with a text encoder.")

    def snippet(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        """Windows and action snippets of entries (any index shape), as tensors in physical units."""
        return {k: torch.from_numpy(np.ascontiguousarray(v[indices])) for k, v in self.snippets.items()}

    # --- the δ update rule ---------------------------------------------------------------------------
    def update(self, key: np.ndarray, preference: Preference, delta: float, top_n: int = 1,
               window: dict[str, np.ndarray] | None = None, text_key: np.ndarray | None = None,
               instruction: str | None = None) -> dict:
        """Incorporate a stated preference (paper §IV-C d).

        If the nearest entries' similarity is >= delta, their stored preference is overwritten (those
        among the top_n whose similarity passes); otherwise a new entry is appended from the current
        window (`window`: its observation window and action snippet, physical units).
        Returns {"action": "overwrite"|"append", "indices": [...], "similarity": best}.
        """
        if not isinstance(preference, Preference):
            raise TypeError(f"preference must be a Preference, got {type(preference).__name__}")
        key = np.asarray(key, dtype=np.float32).reshape(1, -1)
        best = -1.0
        if len(self):
            result = self.query(key, top_n)
            best = float(result.scores[0, 0])
            hits = [int(i) for s, i in zip(result.scores[0], result.indices[0], strict=True) if s >= delta]
            if hits:
                for i in hits:
                    self.preferences[i] = self.preferences[i].merged_with(preference)
                    self.entries[i]["preference"] = self.preferences[i].to_dict()
                    self.entries[i]["updated"] = True
                return {"action": "overwrite", "indices": hits, "similarity": best}
        if window is None:
            raise PrefMemError("Appending a new entry needs the current observation window and action snippet")
        missing = set(self.snippets) - set(window)
        if missing:
            raise PrefMemError(f"The new entry's window lacks {sorted(missing)}")
        for k in self.snippets:
            value = np.asarray(window[k], dtype=self.snippets[k].dtype)[None]
            if value.shape[1:] != self.snippets[k].shape[1:]:
                raise PrefMemError(f"New window `{k}` has shape {value.shape[1:]}, memory has {self.snippets[k].shape[1:]}")
            self.snippets[k] = np.concatenate([self.snippets[k], value])
        self.embeddings = np.concatenate([self.embeddings, key])
        self._index.add(key)
        if self.text_embeddings is not None:
            tk = (np.zeros((1, self.text_embeddings.shape[1]), np.float32) if text_key is None
                  else np.asarray(text_key, np.float32).reshape(1, -1))
            self.text_embeddings = np.concatenate([self.text_embeddings, tk])
            self._text_index = None
        self.preferences.append(preference)
        self.entries.append({"episode_index": -1, "frame_index": -1, "preference": preference.to_dict(),
                             "instruction": instruction, "source": "runtime"})
        return {"action": "append", "indices": [len(self) - 1], "similarity": best}

    # --- persistence ---------------------------------------------------------------------------------
    def save(self, root: str | Path | None = None) -> Path:
        """Write the index atomically under `root` (default: where it was loaded from)."""
        root = Path(root) if root is not None else self.root
        if root is None:
            raise PrefMemError("No folder to save the memory to")
        root.mkdir(parents=True, exist_ok=True)
        version = f"index-{uuid.uuid4().hex[:12]}"
        tmp = root / f".{version}.partial"
        tmp.mkdir()
        tensors = {"embeddings": self.embeddings}
        if self.text_embeddings is not None:
            tensors["text_embeddings"] = np.ascontiguousarray(self.text_embeddings, np.float32)
        save_file(tensors, tmp / "embeddings.safetensors")
        save_file({k: np.ascontiguousarray(v) for k, v in self.snippets.items()}, tmp / "snippets.safetensors")
        (tmp / "entries.json").write_text(json.dumps(self.entries))
        manifest = dict(self.manifest, format_version=FORMAT_VERSION, count=len(self), dim=self.dim,
                        text_dim=None if self.text_embeddings is None else int(self.text_embeddings.shape[1]),
                        checksum=_checksum([tmp / "embeddings.safetensors", tmp / "snippets.safetensors",
                                            tmp / "entries.json"]))
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
        for f in tmp.iterdir():  # make the contents durable before they become visible
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, root / version)
        previous = (root / "CURRENT").read_text().strip() if (root / "CURRENT").is_file() else None
        _atomic_write_text(root / "CURRENT", version)
        self.manifest, self.root = manifest, root
        for stale in root.glob("index-*"):  # keep the live and the previous index only
            if stale.name not in (version, previous):
                shutil.rmtree(stale, ignore_errors=True)
        for partial in root.glob(".index-*.partial"):
            shutil.rmtree(partial, ignore_errors=True)
        return root / version

    @classmethod
    def load(cls, root: str | Path, index_kind: str = "auto", faiss_min_entries: int = 20_000) -> "PrefMem":
        root = Path(root)
        current = root / "CURRENT"
        if not current.is_file():
            raise PrefMemError(f"{root} is not a PrefMem folder (no CURRENT file); build one with "
                               "`lerobot-ragdiff-memory build`")
        folder = root / current.read_text().strip()
        try:
            manifest = json.loads((folder / "manifest.json").read_text())
            files = [folder / "embeddings.safetensors", folder / "snippets.safetensors", folder / "entries.json"]
            if _checksum(files) != manifest.get("checksum"):
                raise PrefMemError(f"Memory index {folder} is corrupt: checksum mismatch")
            tensors = load_file(files[0])
            snippets = load_file(files[1])
            entries = json.loads(files[2].read_text())
        except PrefMemError:
            raise
        except Exception as err:  # noqa: BLE001  (any unreadable file means a corrupt memory)
            raise PrefMemError(f"Memory index {folder} cannot be read: {err}") from err
        if manifest.get("format_version") != FORMAT_VERSION:
            raise PrefMemError(f"Memory format {manifest.get('format_version')} is not supported "
                               f"(expected {FORMAT_VERSION})")
        return cls(tensors["embeddings"], snippets, entries, manifest, tensors.get("text_embeddings"), root,
                   index_kind, faiss_min_entries)

    # --- Hub ----------------------------------------------------------------------------------------
    def push_to_hub(self, repo_id: str, private: bool | None = None, commit_message: str = "Upload PrefMem") -> str:
        from huggingface_hub import HfApi

        if self.root is None:
            raise PrefMemError("Save the memory to a folder before pushing it")
        api = HfApi()
        api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
        info = api.upload_folder(repo_id=repo_id, repo_type="dataset", folder_path=str(self.root),
                                 commit_message=commit_message, ignore_patterns=[".*"])
        return getattr(info, "commit_url", str(info))

    @classmethod
    def from_pretrained(cls, source: str, revision: str | None = None, **kwargs) -> "PrefMem":
        """Load from a local folder, or download a dataset repo from the Hub (or its local cache)."""
        if Path(source).is_dir():
            return cls.load(source, **kwargs)
        from huggingface_hub import snapshot_download

        folder = snapshot_download(repo_id=source, repo_type="dataset", revision=revision)
        return cls.load(folder, **kwargs)
