"""Pushing a checkpoint folder to the Hugging Face Hub, and checking before training that a push can work.

`DecisionTrainer.create_model_card` renders the project's card (`card.py`), so the Trainer's own hub path
(`--push_to_hub`, `--hub_strategy`, `trainer.push_to_hub()`) uploads it. `push_checkpoint` is for what the
Trainer cannot do: push a run folder that is already on disk (a finished run, or one re-evaluated later)
without a Trainer, and without the Trainer's `training_args.bin` pickle. `check_push_access` checks, before
training, that a push can work.
"""

from __future__ import annotations

from pathlib import Path

from huggingface_hub import HfApi
from huggingface_hub.errors import HFValidationError
from huggingface_hub.utils import validate_repo_id

from .card import write_model_card

# Not uploaded by push_checkpoint: intermediate Trainer checkpoints (optimizer state, several copies of the
# weights; the final model is at the top level) and training_args.bin (a pickle, which loading would run as
# code; training_args.json holds the same fields and the card shows them).
PUSH_IGNORE_PATTERNS = ["checkpoint-*/", "training_args.bin", "__pycache__/", "*.pyc"]


def check_push_access(repo_id: str | None, output_dir: str | Path, token: str | None = None) -> str:
    """Check, before any training, that `--push_to_hub` can work: the hub is not in offline mode, the repo id
    is valid, and a token is there, accepted by the hub and allowed to write. Returns the repo id the Trainer
    will push to: `repo_id` (`--hub_model_id`), or, as the Trainer does without one, the output_dir's folder
    name, under the token owner's namespace when it has none.

    Raises ValueError saying what is wrong and what to do. The token check is one request (`whoami`).
    """
    from huggingface_hub import get_token, is_offline_mode
    from huggingface_hub.errors import HfHubHTTPError

    name = repo_id or Path(output_dir).absolute().name
    where = f"--hub_model_id {repo_id}" if repo_id else f"--push_to_hub without --hub_model_id (repo {name!r})"
    if is_offline_mode():
        raise ValueError(
            f"{where}: the hub is in offline mode (HF_HUB_OFFLINE or TRANSFORMERS_OFFLINE is set), so the push "
            "would fail after training; unset it, or drop --push_to_hub and push the output_dir later with "
            "hf_s4dm.hub.push_checkpoint"
        )
    if name.count("/") > 1:
        raise ValueError(f"{where}: a hub repo id is 'name' or 'owner/name', got {name!r}")
    try:
        validate_repo_id(name)
    except HFValidationError as exc:
        raise ValueError(
            f"{where}: {name!r} is not a valid hub repo id ({exc}); pass --hub_model_id OWNER/NAME"
        ) from None
    token = token or get_token()
    if not token:
        raise ValueError(
            f"{where}: no hub token; log in with `hf auth login`, set HF_TOKEN, or pass --hub_token"
        )
    try:
        info = HfApi().whoami(token=token)
    except HfHubHTTPError as exc:
        status = getattr(getattr(exc, "response", None), "status_code", None)
        if status == 401:
            raise ValueError(
                f"{where}: the hub rejected the token (401); log in again with `hf auth login` or pass a valid "
                "--hub_token"
            ) from None
        raise ValueError(
            f"{where}: the hub could not check the token ({exc}); try again, or drop --push_to_hub"
        ) from None
    except Exception as exc:  # noqa: BLE001 - no network: the hub client's transport errors (httpx's ConnectError, ...)
        raise ValueError(
            f"{where}: the hub could not be reached ({type(exc).__name__}: {exc}); check the network, or drop "
            "--push_to_hub and push the output_dir later with hf_s4dm.hub.push_checkpoint"
        ) from None
    role = ((info.get("auth") or {}).get("accessToken") or {}).get("role")
    if role == "read":
        raise ValueError(
            f"{where}: the token of {info.get('name')!r} is read-only; create a write token at "
            "https://huggingface.co/settings/tokens and log in with it"
        )
    return name if "/" in name else f"{info.get('name')}/{name}"


def push_checkpoint(
    output_dir: str | Path,
    repo_id: str,
    private: bool = False,
    token: str | None = None,
    commit_message: str = "Upload hf_s4dm checkpoint and model card",
    dataset_id: str | None = None,
    model_name: str | None = None,
    license: str | None = None,
) -> str:
    """Write the model card into `output_dir` and upload the folder to the hub model repo `repo_id` (created
    if needed); returns the repo URL.

    For a run folder already on disk, without a Trainer (a finished run, or one re-evaluated later); during
    and right after training, use the Trainer's own path (`--push_to_hub`, `trainer.push_to_hub()`), which
    renders the same card through `DecisionTrainer.create_model_card`.

    Skips `PUSH_IGNORE_PATTERNS` (checkpoint-*/ subfolders, training_args.bin). Raises ValueError for a bad
    `repo_id` and FileNotFoundError when `output_dir` lacks config.json or model.safetensors, both before any
    request to the hub.
    """
    if not isinstance(repo_id, str) or repo_id.count("/") > 1:
        raise ValueError(f"push_checkpoint: repo_id must be 'name' or 'owner/name', got {repo_id!r}")
    try:
        validate_repo_id(repo_id)
    except HFValidationError as exc:
        raise ValueError(f"push_checkpoint: repo_id {repo_id!r} is not a valid hub repo id: {exc}") from exc
    folder = Path(output_dir)
    for required in ("config.json", "model.safetensors"):
        if not (folder / required).is_file():
            raise FileNotFoundError(
                f"{folder / required}: not found; push a folder saved by trainer.save_model() "
                "(hf-s4dm train's output_dir)"
            )
    write_model_card(folder, dataset_id=dataset_id, model_name=model_name, repo_id=repo_id, license=license)
    api = HfApi(token=token)
    repo_url = api.create_repo(repo_id, private=private, exist_ok=True, repo_type="model", token=token)
    api.upload_folder(
        repo_id=repo_url.repo_id,
        folder_path=folder,
        repo_type="model",
        commit_message=commit_message,
        ignore_patterns=PUSH_IGNORE_PATTERNS,
        token=token,
    )
    return str(repo_url)
