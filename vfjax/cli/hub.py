"""`vf push` and the Hub cache of `vf serve`: an export as a Hugging Face model repository.

`vf push EXPORT REPO_ID` uploads an export's files with huggingface_hub (create_repo, then one
commit of upload_folder), with the token huggingface_hub finds (`$HF_TOKEN`, else `hf auth
login`'s). `resolve_export` turns `vf serve`'s argument into a directory: an existing directory
as it is, else a repo id (`ORG/NAME[@REVISION]`) found in the local Hugging Face cache, never
downloaded. huggingface_hub is imported inside the functions (docs/serving.md).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated

import typer

from vfjax.formats.errors import VfError

# ORG/NAME, optionally @REVISION (a branch, a tag or a commit), as `vf serve` takes it.
REPO_REF = re.compile(r"^(?P<repo>[A-Za-z0-9][\w.-]*/[\w.-]*[A-Za-z0-9])(?:@(?P<rev>[\w./-]+))?$")


class HubError(VfError):
    """The Hub cannot be reached or refused, or a repo is not in the local cache."""


def hub_cache() -> Path:
    """The cache huggingface_hub reads: `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else its default
    (read now, not when huggingface_hub was imported)."""
    from huggingface_hub import constants

    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"])
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]) / "hub"
    return Path(constants.HF_HUB_CACHE)


def resolve_export(arg: str) -> Path:
    """An export directory: `arg` itself if it is a directory, else the cached snapshot of the
    Hub model repo it names (ORG/NAME[@REVISION], default revision main). Never downloads."""
    path = Path(arg)
    m = REPO_REF.match(arg)
    if path.is_dir() or m is None:
        return path  # not a repo id: the export reader says what is wrong with the path
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    repo, rev, cache = m["repo"], m["rev"], hub_cache()
    try:
        return Path(snapshot_download(repo, revision=rev, cache_dir=cache, local_files_only=True))
    except LocalEntryNotFoundError:
        raise HubError(
            f"{arg}: no such directory, and the model repo {repo}"
            f"{f' at revision {rev}' if rev else ''} is not in the Hugging Face cache {cache} "
            f"(vf serve never downloads: run `hf download {repo}"
            f"{f' --revision {rev}' if rev else ''}` where the Hub is reachable, or set "
            "HF_HUB_CACHE)"
        ) from None


def push(
    export_dir: Annotated[Path, typer.Argument(help="A directory written by `vf export`.")],
    repo_id: Annotated[str, typer.Argument(help="The Hub model repo, ORG/NAME (made if new).")],
    private: Annotated[bool, typer.Option(help="Make a new repo private.")] = False,
    revision: Annotated[
        str | None, typer.Option(help="The branch to commit to (default: main).")
    ] = None,
    message: Annotated[
        str | None, typer.Option(help="The commit message (default: names the run).")
    ] = None,
) -> None:
    """Upload an export to the Hugging Face Hub as a model repository, card and all.

    The token is huggingface_hub's: $HF_TOKEN, else the one `hf auth login` saved; $HF_ENDPOINT
    names another Hub. Then `vf serve ORG/NAME` serves it from the cache that `hf download
    ORG/NAME` fills. Example:

        vf push critic/ my-lab/aloha-critic --private
    """
    from vfjax.cli.errors import check
    from vfjax.formats.export import EXPORT_FILES, check_complete_export

    config = check_complete_export(export_dir)
    m = REPO_REF.match(repo_id)
    check(m is not None and m["rev"] is None, f"{repo_id!r} is not a Hub repo id (ORG/NAME)")
    from huggingface_hub import HfApi, constants
    from huggingface_hub.errors import HfHubHTTPError, HFValidationError, OfflineModeIsEnabled
    from huggingface_hub.utils import validate_repo_id

    try:  # the Hub's own rule on top of the shape (no "--" or "..", at most 96 characters)
        validate_repo_id(repo_id)
    except HFValidationError as e:
        raise HubError(f"{repo_id!r} is not a Hub repo id: {e}") from None

    endpoint = (os.environ.get("HF_ENDPOINT") or constants.ENDPOINT).rstrip("/")
    # huggingface_hub's own rule: either variable switches the Hub off.
    offline = [
        v
        for v in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")
        if os.environ.get(v, "").upper() in constants.ENV_VARS_TRUE_VALUES
    ]
    switched_off = (
        f"{' and '.join(offline or ['HF_HUB_OFFLINE'])} {'are' if len(offline) > 1 else 'is'} "
        f"set: the Hub ({endpoint}) is switched off; unset it to push"
    )
    if offline:
        raise HubError(switched_off)
    api = HfApi(endpoint=endpoint)
    text = message or f"vf export of run {config['run']['name']} (members {config['members']})"
    try:
        url = api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
        if revision:
            api.create_branch(repo_id, branch=revision, exist_ok=True)
        commit = api.upload_folder(
            repo_id=repo_id,
            folder_path=export_dir,
            allow_patterns=list(EXPORT_FILES),
            revision=revision,
            commit_message=text,
        )
    except OfflineModeIsEnabled:
        raise HubError(switched_off) from None
    except HfHubHTTPError as e:
        status = getattr(e.response, "status_code", None)
        hint = {
            401: "no valid token: set $HF_TOKEN or run `hf auth login`",
            403: f"the token may not write to {repo_id}",
        }.get(status, str(e).splitlines()[0])
        raise HubError(f"the Hub at {endpoint} refused {repo_id} (HTTP {status}): {hint}") from None
    except OSError as e:  # requests' connection errors and timeouts are OSErrors without a file
        if e.filename is not None:
            raise
        raise HubError(
            f"cannot reach the Hub at {endpoint} ({type(e).__name__}): check the network, or "
            "$HF_ENDPOINT; nothing was uploaded"
        ) from None
    typer.echo(f"pushed {export_dir} to {url}: {commit.commit_url}")
