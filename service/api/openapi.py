"""The OpenAPI document as YAML, generated from the app (``meshtex openapi`` writes openapi.yaml)."""

from __future__ import annotations

import yaml

from service.domain.settings import Settings


def openapi_yaml() -> str:
    import fakeredis

    from service.api.app import create_app

    settings = Settings(redis_url=None, storage_url="file:///tmp/meshtex-openapi")
    app = create_app(settings, redis=fakeredis.FakeStrictRedis(), aredis=None)
    return yaml.safe_dump(app.openapi(), sort_keys=False, allow_unicode=True)
