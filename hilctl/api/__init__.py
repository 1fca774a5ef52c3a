"""The operator service: a FastAPI app that talks to the loop only through its command socket."""
