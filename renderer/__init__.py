"""probebake renderer: pure baking + preview library (no HTTP, no queue, no DB).

Data flow (DESIGN.md): scene -> volumes/placement -> capture -> lighting/transport
-> project -> formats -> preview.
"""

__version__ = "0.1.0"
