"""The default backend: each job attempt in its own spawned worker process.

``spawn`` (not ``fork``): the service process has threads (uvicorn, the supervisor, torch's
pool) and forking a threaded process can deadlock the child. The worker receives only strings
and reads everything else from the store.
"""

from __future__ import annotations

import multiprocessing
import signal
from multiprocessing.process import BaseProcess

from hybrid_agent.training import worker


class ProcessHandle:
    def __init__(self, process: BaseProcess) -> None:
        self.process = process

    @property
    def pid(self) -> int | None:
        return self.process.pid

    def alive(self) -> bool:
        return self.process.is_alive()

    def exit_reason(self) -> str | None:
        code = self.process.exitcode
        if code is None or code == 0:
            return None
        if code < 0:
            return f"worker killed by {signal.Signals(-code).name}"
        return f"worker exited with code {code}"

    def stop(self) -> None:
        self.process.terminate()  # SIGTERM: the worker checkpoints at its next report

    def kill(self) -> None:
        self.process.kill()


class LocalBackend:
    name = "local"

    def __init__(self) -> None:
        self._context = multiprocessing.get_context("spawn")

    def launch(self, job_id: str, attempt: int, settings_json: str) -> ProcessHandle:
        process = self._context.Process(
            target=worker.main,
            args=(job_id, attempt, settings_json),
            name=f"hybrid-agent-job-{job_id[:8]}-{attempt}",
        )
        process.start()
        return ProcessHandle(process)

    def close(self) -> None:
        """Nothing to release: processes are stopped by the supervisor."""
