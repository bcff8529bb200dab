"""The FastAPI shell of the gateway (routes, schemas, auth); never computes a pose."""
