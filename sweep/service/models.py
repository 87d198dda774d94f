"""Request and response models of the HTTP API (``/v1``). The spec itself is :class:`sweep.spec.CampaignSpec`.

Errors are RFC 9457 problem details (``application/problem+json``): :class:`Problem`, with ``errors``
naming each invalid field.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["State", "Progress", "Campaign", "CampaignUpdate", "CampaignPage", "Event", "EventPage", "QueueEntry",
           "Queue", "Caps", "SchedulerHealth", "Health", "Version", "SummaryRow", "Summary", "AtlasInfo",
           "FieldError", "Problem"]

State = Literal["queued", "running", "cancelling", "succeeded", "failed", "cancelled"]


class Progress(BaseModel):
    units_total: int
    units_done: int = Field(description="units committed, the failed ones included")
    units_failed: int
    points_total: int
    points_done: int
    points_failed: int
    fraction: float = Field(description="points done / points total")
    points_per_second: float | None = Field(None, description="rate of the current run")
    eta_seconds: float | None = Field(None, description="remaining points / rate of the current run")


class Campaign(BaseModel):
    id: str
    owner: str
    state: State
    priority: int
    spec_hash: str
    spec: dict[str, Any] = Field(description="the campaign spec (canonical JSON form)")
    created: datetime
    updated: datetime
    started: datetime | None = None
    finished: datetime | None = None
    cancel_requested: bool = False
    resubmit_requested: bool = False
    runs: int = Field(description="how many times a run of it has started")
    message: str | None = None
    progress: Progress
    seq: int = Field(description="number of its last event (for long polls and event streams)")
    links: dict[str, str]


class CampaignUpdate(BaseModel):
    """``PATCH /campaigns/{id}``: what may change after a submission."""

    model_config = ConfigDict(extra="forbid", strict=True)  # "5" is not a priority (nor 5.0, nor true)
    priority: int = Field(ge=-100, le=100, description="higher starts first among its owner's queued campaigns")


class CampaignPage(BaseModel):
    items: list[Campaign]
    next_cursor: str | None = Field(None, description="pass as `cursor` for the next page")


class Event(BaseModel):
    seq: int
    time: datetime
    type: str
    data: dict[str, Any]


class EventPage(BaseModel):
    campaign_id: str
    events: list[Event]
    last_seq: int = Field(description="pass as `after` for the next page")
    finished: bool = Field(description="the campaign is in a terminal state and no event follows")


class QueueEntry(BaseModel):
    id: str | None = Field(None, description="null for other users' campaigns (unless you are an admin)")
    owner: str | None = None
    state: State
    priority: int
    position: int | None = Field(None, description="0-based order in which queued campaigns would start")


class Caps(BaseModel):
    max_running: int
    user_max_queued: int
    user_max_running: int
    max_points: int
    max_cells: int
    max_body_bytes: int
    max_units: int
    max_chunk_files: int
    user_max_streams: int
    user_max_polls: int


class Queue(BaseModel):
    running: list[QueueEntry]
    queued: list[QueueEntry]
    caps: Caps
    scheduler_connected: bool


class SchedulerHealth(BaseModel):
    connected: bool
    address: str | None = None
    embedded: bool
    workers: int = 0
    threads: int = 0
    lost_since: datetime | None = None
    reconnects: int = 0
    last_error: str | None = None


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    scheduler: SchedulerHealth
    database: Literal["ok"]
    campaigns: dict[str, int]


class Version(BaseModel):
    sweep: str
    api: str
    python: str | None = None  # with a token only
    packages: dict[str, str]  # with a token only (empty without)


class SummaryRow(BaseModel):
    branch: int
    gamma: float
    h: float
    points: int
    computed: int
    states: int
    failed: int
    stable_fraction: float | None
    unstable: int | None = Field(None, description="points whose instability converges as the lattice grows")
    finite_size: int | None = Field(None, description="points unstable on the reference lattice only: the growth "
                                                     "rate falls toward zero as the lattice grows")
    unresolved: int | None = Field(None, description="unstable points the lattices tried do not settle")
    max_re_lambda: float | None
    omega_at: float | None
    c1_at: float | None


class Summary(BaseModel):
    campaign_id: str
    tol: float
    rows: list[SummaryRow]


class AtlasInfo(BaseModel):
    campaign_id: str
    path: str = Field(description="the zarr v3 store, on the service's file system")
    spec_hash: str
    exists: bool
    complete: bool
    units: dict[str, int]
    points: dict[str, int]
    open_with: str = Field(description="Python that opens it lazily")


class FieldError(BaseModel):
    field: str
    message: str


class Problem(BaseModel):
    """RFC 9457 problem details."""

    model_config = ConfigDict(extra="allow")
    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    errors: list[FieldError] | None = None
