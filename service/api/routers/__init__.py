"""The API's routers, one module per resource family; each exports a module-level `router`."""
