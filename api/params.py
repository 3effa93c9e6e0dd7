"""Query, path and header parameters that several routes share, each bound in the schema.

Every paged list takes ``limit``/``offset`` through these aliases, so its bounds and defaults
are the same wherever it is served:

- a list of resources (episodes, jobs, analyses, models): ``ListLimit = LIST_DEFAULT``;
- the items one resource recorded (a job's events and planner calls, an episode's strategy
  changes and planner calls): ``PageLimit = PAGE_DEFAULT``.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Query

from api.validation import MAX_INDEX

LIST_DEFAULT, LIST_MAX = 50, 500
PAGE_DEFAULT, PAGE_MAX = 1000, 10_000

ListLimit = Annotated[int, Query(ge=1, le=LIST_MAX, description="Items per page.")]
PageLimit = Annotated[int, Query(ge=1, le=PAGE_MAX, description="Items per page.")]
Offset = Annotated[int, Query(ge=0, le=MAX_INDEX, description="Items to skip.")]
