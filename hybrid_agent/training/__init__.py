"""Training jobs: the job spec, the curriculum runner, the supervisor and its backends.

- :mod:`~hybrid_agent.training.spec`: :class:`JobSpec`, validated against the env up front;
- :mod:`~hybrid_agent.training.curriculum`: :class:`CurriculumRunner`, stages in order with
  advance rules, budgets and checkpoints (a plain training job is one stage);
- :mod:`~hybrid_agent.training.supervisor`: :class:`~.supervisor.JobSupervisor`, which starts
  queued jobs on a backend (:mod:`.local_backend` processes or :mod:`.ray_backend` tasks),
  notices lost workers and resumes their jobs;
- :mod:`~hybrid_agent.training.worker`: one attempt of one job, reporting to the store.

Only the light modules are imported here; the supervisor and worker pull in torch.
"""

from hybrid_agent.training.curriculum import CurriculumRunner, RunnerState
from hybrid_agent.training.spec import EvalSchedule, JobSpec

__all__ = ["CurriculumRunner", "EvalSchedule", "JobSpec", "RunnerState"]
