"""The network service around the guard core: FastAPI/uvicorn relay, REST, store, metrics."""
