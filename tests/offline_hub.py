"""Run a LeRobot CLI with huggingface_hub's upload boundary replaced by a recorder (no network).

Usage: ``python tests/offline_hub.py RECORD.json lerobot-train --flag ...``. Every
``HfApi.create_repo`` / ``HfApi.upload_folder`` call is appended to RECORD.json with the uploaded
file names and the model card's text, so a test can assert what would have reached the hub.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

from huggingface_hub import HfApi, ModelCard, RepoUrl

RECORD = Path(sys.argv[1])
CALLS: list[dict] = []


def _save() -> None:
    RECORD.write_text(json.dumps(CALLS, indent=2))


def create_repo(self, repo_id, **kwargs):
    CALLS.append({"call": "create_repo", "repo_id": repo_id})
    _save()
    return RepoUrl(f"https://huggingface.co/{repo_id}")


def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, **kwargs):
    folder = Path(folder_path)
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    card = folder / "README.md"
    CALLS.append(
        {
            "call": "upload_folder",
            "repo_id": repo_id,
            "files": files,
            "allow_patterns": allow_patterns,
            "card": card.read_text() if card.exists() else None,
        }
    )
    _save()
    url = f"https://huggingface.co/{repo_id}"
    return SimpleNamespace(repo_url=SimpleNamespace(url=url), commit_url=url, oid="0" * 40)


HfApi.create_repo = create_repo
HfApi.upload_folder = upload_folder
# LeRobot's main branch (0.6.2) validates the model card it renders with the Hub's YAML endpoint (a request).
ModelCard.validate = lambda self, *args, **kwargs: None

if __name__ == "__main__":
    command = sys.argv[2]
    sys.argv = [command, *sys.argv[3:]]
    if command == "lerobot-train":
        from lerobot.scripts.lerobot_train import main
    else:
        raise SystemExit(f"unsupported command {command}")
    main()
