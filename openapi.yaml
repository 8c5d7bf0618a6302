# Placeholder until the job API lands: `meshtex openapi` will generate this file from the app.
openapi: 3.1.0
info:
  title: meshtex
  version: 0.1.0
paths: {}
