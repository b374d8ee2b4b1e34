"""A local stand-in for the Hugging Face hub, serving what huggingface_hub 1.x asks of it for the downloads featcache
makes (read from its hf_api.py, file_download.py and _snapshot_download.py, and lerobot's dataset_metadata.py):

- ``GET /api/{datasets|models}/{repo}/refs``: branches and tags (``list_repo_refs``: lerobot's version-tag lookup).
- ``GET /api/{datasets|models}/{repo}/revision/{rev}``: ``id``, ``sha``, ``siblings`` (``repo_info``, through
  ``resolve_revision`` and ``snapshot_download``).
- ``GET /api/{datasets|models}/{repo}/tree/{rev}?recursive=``: the file listing ``snapshot_download`` fetches once per
  commit and caches.
- ``HEAD|GET /{repo}/resolve/{rev}/{path}`` and ``/datasets/{repo}/resolve/{rev}/{path}``: a small file answers 200
  with ``ETag`` (its git blob id), ``X-Repo-Commit`` and ``Content-Length``; an LFS file answers, as the hub does,
  302 to the CDN with ``X-Linked-Etag`` (its sha256), ``X-Linked-Size`` and ``X-Repo-Commit``.
- ``HEAD|GET /cdn/{sha256}`` on host ``localhost`` (the endpoint is ``127.0.0.1``): the LFS bytes. Being another host
  name, huggingface_hub treats it as the hub's CDN: it reads the size and ETag off the redirect and sends no token.

Range requests (``bytes=N-``, what huggingface_hub sends to resume) get 206. A gated repo's metadata is public and its
files are not, as on the hub: without a granted token, ``resolve`` answers 401 (no token) or 403 with
``X-Error-Code: GatedRepo``. Errors carry the ``X-Error-Code`` huggingface_hub maps to its exceptions.
Not served: xet (huggingface_hub uses it only where a HEAD answer carries ``X-Xet-Hash``, which these never do),
uploads, and every other route: those answer 404 and are recorded as route ``unknown``.

Every request is recorded. Faults make chosen requests answer a status, or cut a file body at an offset and drop the
connection. The server binds 127.0.0.1 only.
"""

from __future__ import annotations

import hashlib
import json
import re
import socket
import threading
import traceback
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

__all__ = ["Fault", "HubServer", "Request", "folder_files"]

_LFS_SUFFIXES = (".safetensors", ".parquet", ".mp4", ".pt", ".bin")  # what the hub's default .gitattributes tracks
_REPO = r"(?P<repo>[^/]+/[^/]+)"
_ROUTES = [
    ("refs", re.compile(rf"^/api/(?P<kind>datasets|models)/{_REPO}/refs$")),
    ("revision", re.compile(rf"^/api/(?P<kind>datasets|models)/{_REPO}/revision/(?P<rev>[^/]+)$")),
    ("tree", re.compile(rf"^/api/(?P<kind>datasets|models)/{_REPO}/tree/(?P<rev>[^/]+)$")),
    ("resolve", re.compile(rf"^/(?P<kind>datasets/)?{_REPO}/resolve/(?P<rev>[^/]+)/(?P<path>.+)$")),
    ("cdn", re.compile(r"^/cdn/(?P<sha256>[0-9a-f]{64})$")),
]
_RANGE = re.compile(r"^bytes=(\d+)-(\d*)$")


def folder_files(root: Path) -> dict[str, bytes]:
    """Every file under ``root``, by its path relative to ``root``: what a repo holding that folder serves."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _git_blob_id(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


@dataclass(frozen=True)
class _File:
    path: str
    data: bytes
    sha256: str
    lfs: bool

    @classmethod
    def of(cls, path: str, data: bytes) -> _File:
        return cls(path, data, hashlib.sha256(data).hexdigest(), path.endswith(_LFS_SUFFIXES))

    @property
    def pointer(self) -> bytes:
        """The git-lfs pointer the repo's git tree holds in place of an LFS file."""
        return f"version https://git-lfs.github.com/spec/v1\noid sha256:{self.sha256}\nsize {len(self.data)}\n".encode()

    @property
    def blob_id(self) -> str:
        return _git_blob_id(self.pointer if self.lfs else self.data)

    def tree_entry(self) -> dict:
        entry: dict = {"type": "file", "oid": self.blob_id, "size": len(self.data), "path": self.path}
        if self.lfs:
            entry["lfs"] = {"oid": self.sha256, "size": len(self.data), "pointerSize": len(self.pointer)}
        return entry


@dataclass
class _Repo:
    kind: str  # "datasets" | "models", as in the API's paths
    repo_id: str
    gated: bool = False
    commits: dict[str, dict[str, _File]] = field(default_factory=dict)
    branches: dict[str, str] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)
    granted: set[str] = field(default_factory=set)  # tokens whose owners accepted the licence

    def commit_of(self, revision: str) -> str | None:
        if revision in self.branches:
            return self.branches[revision]
        if revision in self.tags:
            return self.tags[revision]
        return revision if revision in self.commits else None


@dataclass(frozen=True)
class Request:
    method: str
    host: str
    route: str  # refs, revision, tree, resolve, cdn or unknown
    repo: str | None
    path: str | None  # the file, for resolve and cdn
    status: int
    range: str | None
    token: str | None
    body_bytes: int  # file bytes sent (0 for API answers, HEAD and redirects)


@dataclass
class Fault:
    """Requests matching ``repo`` / ``route`` / ``path`` (None matches all) answer ``status``, or have their file body
    cut at byte ``cut_at`` of the file and the connection dropped; ``times`` requests, or every one while ``times``
    is None."""

    repo: str | None = None
    route: str | None = None
    path: str | None = None
    status: int | None = None
    cut_at: int | None = None
    times: int | None = None

    def matches(self, repo: str | None, route: str, path: str | None) -> bool:
        return (
            (self.times is None or self.times > 0)
            and self.repo in (None, repo)
            and self.route in (None, route)
            and self.path in (None, path)
        )


@dataclass
class _Answer:
    status: int
    headers: dict[str, str] = field(default_factory=dict)
    body: bytes = b""
    file: _File | None = None  # set where the body is file bytes (so a cut fault applies)
    start: int = 0  # offset of ``body`` in ``file``


class HubServer:
    """The hub on ``http://127.0.0.1:<free port>``; ``publish`` repos, then point ``HF_ENDPOINT`` at ``url``."""

    def __init__(self) -> None:
        self._repos: dict[tuple[str, str], _Repo] = {}
        self._blobs: dict[str, tuple[_Repo, _File]] = {}
        self._lock = threading.Lock()
        self.requests: list[Request] = []
        self.faults: list[Fault] = []
        self.bugs: list[str] = []  # tracebacks of requests this server failed to answer
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
        self._server.daemon_threads = True
        self._server.hub = self  # type: ignore[attr-defined]
        self.port = self._server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self._server.serve_forever, name="test-hub", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()

    def reset(self) -> None:
        """An empty hub with an empty log, for the next test."""
        with self._lock:
            self._repos.clear()
            self._blobs.clear()
            self.requests.clear()
            self.faults.clear()
            self.bugs.clear()

    def publish(
        self,
        kind: str,
        repo_id: str,
        files: dict[str, bytes],
        branch: str = "main",
        tags: tuple[str, ...] = (),
        gated: bool = False,
    ) -> str:
        """Commit ``files`` (the whole tree) to ``branch`` of repo ``repo_id`` (``kind``: "dataset" or "model"),
        creating the repo, and point ``tags`` at the commit; returns its sha."""
        api_kind = {"dataset": "datasets", "model": "models"}[kind]
        with self._lock:
            repo = self._repos.setdefault((api_kind, repo_id), _Repo(api_kind, repo_id, gated=gated))
            entries = {path: _File.of(path, data) for path, data in files.items()}
            parent = repo.branches.get(branch, "")
            listing = "\n".join(f"{path} {entry.blob_id}" for path, entry in sorted(entries.items()))
            sha = hashlib.sha1(f"{repo_id}\n{parent}\n{listing}".encode()).hexdigest()
            repo.commits[sha] = entries
            repo.branches[branch] = sha
            repo.tags.update(dict.fromkeys(tags, sha))
            for entry in entries.values():
                if entry.lfs:
                    self._blobs[entry.sha256] = (repo, entry)
        return sha

    def grant(self, kind: str, repo_id: str, token: str) -> None:
        """The owner of ``token`` accepted the gated repo's licence."""
        api_kind = {"dataset": "datasets", "model": "models"}[kind]
        with self._lock:
            self._repos[(api_kind, repo_id)].granted.add(token)

    def fail(self, **fault) -> Fault:
        """Add a ``Fault`` (see there); ``self.faults.clear()`` heals the hub."""
        added = Fault(**fault)
        with self._lock:
            self.faults.append(added)
        return added

    def downloads(self, repo: str | None = None) -> list[str]:
        """Paths of the files whose bytes were sent (whole or in part), one entry per request."""
        return [r.path for r in self.requests if r.body_bytes and repo in (None, r.repo) and r.path is not None]

    def routes(self) -> set[str]:
        return {r.route for r in self.requests}

    # ---- answering, called by the handler's threads

    def _fault(self, repo: str | None, route: str, path: str | None) -> Fault | None:
        with self._lock:
            for fault in self.faults:
                if fault.matches(repo, route, path):
                    if fault.times is not None:
                        fault.times -= 1
                    return fault
        return None

    def _record(self, request: Request) -> None:
        with self._lock:
            self.requests.append(request)

    def answer(self, method: str, target: str, headers: dict[str, str]) -> tuple[_Answer, str, str | None, str | None]:
        """The answer to one request, with its route, repo and file path (for the log and the faults)."""
        url = urlsplit(target)
        for route, pattern in _ROUTES:
            match = pattern.match(url.path)
            if match:
                break
        else:
            return _error(404, None, f"no such route: {url.path}"), "unknown", None, None
        groups = {k: unquote(v) for k, v in match.groupdict().items() if v is not None}
        if route == "cdn":
            blob = self._blobs.get(groups["sha256"])
            if blob is None:
                return _error(404, None, "no such blob"), route, None, None
            repo, entry = blob
            return _file_answer(entry, headers, {"ETag": f'"{entry.sha256}"'}), route, repo.repo_id, entry.path
        kind = "datasets" if groups.get("kind") in ("datasets", "datasets/") else "models"
        repo = self._repos.get((kind, groups["repo"]))
        path = groups.get("path")
        if repo is None:
            return _error(404, "RepoNotFound", "Repository not found"), route, groups["repo"], path
        if route == "refs":
            branches, tags = repo.branches.items(), repo.tags.items()
            refs = {
                "branches": [{"name": n, "ref": f"refs/heads/{n}", "targetCommit": s} for n, s in branches],
                "tags": [{"name": n, "ref": f"refs/tags/{n}", "targetCommit": s} for n, s in tags],
                "converts": [],
            }
            return _json(refs), route, repo.repo_id, None
        sha = repo.commit_of(groups["rev"])
        if sha is None:
            return _error(404, "RevisionNotFound", f"Invalid rev id: {groups['rev']}"), route, repo.repo_id, path
        files = repo.commits[sha]
        if route == "revision":
            info = {
                "id": repo.repo_id,
                "sha": sha,
                "private": False,
                "gated": "manual" if repo.gated else False,
                "disabled": False,
                "siblings": [{"rfilename": p} for p in sorted(files)],
            }
            return _json(info), route, repo.repo_id, None
        if route == "tree":
            recursive = parse_qs(url.query).get("recursive", ["False"])[0].lower() == "true"
            return _json(_tree(files, recursive)), route, repo.repo_id, None
        token = headers.get("authorization", "").removeprefix("Bearer ") or None
        if repo.gated and token not in repo.granted:
            kind_word = "dataset" if kind == "datasets" else "model"
            message = f"Access to {kind_word} {repo.repo_id} is restricted and you are not in the authorized list."
            return _error(401 if token is None else 403, "GatedRepo", message), route, repo.repo_id, path
        entry = files.get(path or "")
        if entry is None:
            answer = _error(404, "EntryNotFound", f"{path} does not exist on {groups['rev']}")
            answer.headers["X-Repo-Commit"] = sha
            return answer, route, repo.repo_id, path
        common = {"X-Repo-Commit": sha}
        if entry.lfs:
            host = headers.get("host", f"127.0.0.1:{self.port}").rsplit(":", 1)[-1]
            location = f"http://localhost:{host}/cdn/{entry.sha256}"
            redirect = {
                "Location": location,
                "ETag": f'"{entry.blob_id}"',
                "X-Linked-Etag": f'"{entry.sha256}"',
                "X-Linked-Size": str(len(entry.data)),
                "Content-Length": "0",
            }
            return _Answer(302, common | redirect), route, repo.repo_id, path
        return _file_answer(entry, headers, common | {"ETag": f'"{entry.blob_id}"'}), route, repo.repo_id, path


def _tree(files: dict[str, _File], recursive: bool) -> list[dict]:
    folders = sorted({"/".join(p.split("/")[:i]) for p in files for i in range(1, p.count("/") + 1)})
    entries = [{"type": "directory", "oid": _git_blob_id(f.encode()), "size": 0, "path": f} for f in folders]
    entries += [files[p].tree_entry() for p in sorted(files)]
    return entries if recursive else [e for e in entries if "/" not in e["path"]]


def _json(data: object) -> _Answer:
    return _Answer(200, {"Content-Type": "application/json"}, json.dumps(data).encode())


def _error(status: int, code: str | None, message: str) -> _Answer:
    """An error as the hub sends it: ``X-Error-Code`` (where it has one) is what huggingface_hub maps to its errors."""
    headers = {"Content-Type": "application/json", "X-Error-Message": message} | ({"X-Error-Code": code} if code else {})
    return _Answer(status, headers, json.dumps({"error": message}).encode())


def _file_answer(entry: _File, request_headers: dict[str, str], headers: dict[str, str]) -> _Answer:
    size = len(entry.data)
    headers = headers | {"Accept-Ranges": "bytes", "Content-Type": "application/octet-stream"}
    wanted = _RANGE.match(request_headers.get("range", ""))
    if wanted:
        start, stop = int(wanted[1]), int(wanted[2]) + 1 if wanted[2] else size
        if start >= size:
            return _Answer(416, headers | {"Content-Range": f"bytes */{size}"})
        stop = min(stop, size)
        body = entry.data[start:stop]
        return _Answer(206, headers | {"Content-Range": f"bytes {start}-{stop - 1}/{size}"}, body, entry, start)
    return _Answer(200, headers, entry.data, entry, 0)


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive, as httpx's pooled connections expect

    def do_GET(self) -> None:
        self._serve("GET")

    def do_HEAD(self) -> None:
        self._serve("HEAD")

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base class's name
        """Quiet: the hub records every request itself."""

    def _serve(self, method: str) -> None:
        hub: HubServer = self.server.hub  # type: ignore[attr-defined]
        headers = {k.lower(): v for k, v in self.headers.items()}
        try:
            answer, route, repo, path = hub.answer(method, self.path, headers)
        except Exception:  # a bug of this server: answer, and let the test fail on it
            hub.bugs.append(traceback.format_exc())
            answer, route, repo, path = _error(500, None, "test hub bug"), "bug", None, None
        fault = hub._fault(repo, route, path)
        if fault is not None and fault.status is not None:
            answer = _error(fault.status, None, f"injected {fault.status}")
        body = b"" if method == "HEAD" else answer.body
        cut = fault is not None and fault.cut_at is not None and answer.file is not None and method == "GET"
        if cut:
            body = body[: max(0, fault.cut_at - answer.start)]
        hub._record(
            Request(
                method=method,
                host=headers.get("host", ""),
                route=route,
                repo=repo,
                path=path,
                status=answer.status,
                range=headers.get("range"),
                token=headers.get("authorization", "").removeprefix("Bearer ") or None,
                body_bytes=len(body) if answer.file is not None else 0,
            )
        )
        self.send_response(answer.status)
        for name, value in answer.headers.items():
            self.send_header(name, value)
        if "Content-Length" not in answer.headers:
            self.send_header("Content-Length", str(len(answer.body)))
        self.end_headers()
        self.wfile.write(body)
        self.wfile.flush()
        if cut:  # fewer bytes than Content-Length, then the connection goes: what a dropped download looks like
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)

