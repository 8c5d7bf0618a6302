"""The command line, the composition root: engine commands, serve, worker, submit, openapi and
hash-key, with the embedded wiring of ``serve`` and the HTTP client of ``submit`` beside it."""
