"""The HTTP face: the app factory, its dependencies, one routes module per resource, problem+json,
uploads, metrics and the dashboard. No torch, no worker."""
