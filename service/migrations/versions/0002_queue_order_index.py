"""An index on bakes (status, created_at, id): the order in which queued bakes are claimed, and the
per-owner counts of queued bakes (owner, status).

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_bakes_queue_order", "bakes", ["status", "created_at", "id"])
    op.create_index("ix_bakes_owner_status", "bakes", ["owner", "status"])


def downgrade() -> None:
    op.drop_index("ix_bakes_owner_status", "bakes")
    op.drop_index("ix_bakes_queue_order", "bakes")
