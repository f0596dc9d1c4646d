"""REST + WebSocket API (docs/api.md): one router per resource."""
