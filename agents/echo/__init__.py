"""The echo agent: the example of docs/agents.md (one module + one line in agents/runtime/registry.py)."""
