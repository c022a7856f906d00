"""Route dependencies: the service state and the tenant, written once."""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.artifacts import Artifacts
from service.config import Settings
from service.events import EventHub
from service.problems import ProblemError
from service.runner import BakeRunner
from service.store import Store

PUBLIC_TENANT = "public"


@dataclass
class Service:
    settings: Settings
    store: Store
    artifacts: Artifacts
    hub: EventHub
    runner: BakeRunner


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]

_bearer = HTTPBearer(auto_error=False, description="a token of PROBEBAKE_TOKENS; needed only when it is set")


def get_tenant(service: ServiceDep,
               credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> str:
    """The caller's tenant. Without configured tokens everyone is the one tenant `public`."""
    tokens = service.settings.tokens
    if not tokens:
        return PUBLIC_TENANT
    if credentials is not None:
        for token, tenant in tokens.items():
            if hmac.compare_digest(credentials.credentials.encode(), token.encode()):
                return tenant
    raise ProblemError(401, "unauthorized",
                       "a bearer token is required" if credentials is None else "the bearer token is unknown",
                       field="Authorization", headers={"WWW-Authenticate": "Bearer"})


Tenant = Annotated[str, Depends(get_tenant)]
