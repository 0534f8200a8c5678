"""The v1 HTTP routers, one module per resource: scenes, bakes (records, cancel, events), outputs
(files, previews, sampling) and health. service.api gathers them into one router."""
