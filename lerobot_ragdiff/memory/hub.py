"""A memory folder on the Hugging Face Hub: pushed and fetched as a dataset repo."""

from pathlib import Path

from .checks import check_revision
from .errors import PrefMemError

__all__ = ["download_folder", "push_folder"]


def push_folder(root: Path, repo_id: str, private: bool | None, commit_message: str) -> str:
    """Upload the memory folder `root` (its hidden files, like the lock, excepted); returns the commit's URL."""
    from huggingface_hub import HfApi

    api = HfApi()
    api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
    info = api.upload_folder(repo_id=repo_id, repo_type="dataset", folder_path=str(root),
                             commit_message=commit_message, ignore_patterns=[".*", "**/.*"])
    return getattr(info, "commit_url", str(info))


def download_folder(source: str, revision: str | None) -> str:
    """The local folder of the Hub dataset repo `source` at `revision` (downloaded, or from the cache)."""
    check_revision(revision)
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HFValidationError, HfHubHTTPError, LocalEntryNotFoundError

    try:
        return snapshot_download(repo_id=source, repo_type="dataset", revision=revision)
    except (HFValidationError, HfHubHTTPError, LocalEntryNotFoundError) as err:
        at = f" at {revision!r}" if revision else ""
        raise PrefMemError(f"No memory at {source!r}: there is no such local folder, and it cannot be "
                           f"fetched as a Hub dataset repo{at} ({err})") from err
