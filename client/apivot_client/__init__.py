"""Typed client for the APIVOT /plan contract."""

from .models import (
    PRIMITIVE_OPS,
    SCHEMA_VERSION,
    Action,
    CheckpointIdentity,
    ErrorBody,
    ErrorDetail,
    InvalidAction,
    Latent,
    PlannerInfo,
    PlannersResponse,
    PlanRequest,
    PlanResponse,
    SceneObject,
    Timing,
    TraceStep,
    Usage,
)

__all__ = [
    "PRIMITIVE_OPS",
    "SCHEMA_VERSION",
    "Action",
    "CheckpointIdentity",
    "ErrorBody",
    "ErrorDetail",
    "InvalidAction",
    "Latent",
    "PlannerInfo",
    "PlannersResponse",
    "PlanRequest",
    "PlanResponse",
    "SceneObject",
    "Timing",
    "TraceStep",
    "Usage",
]
