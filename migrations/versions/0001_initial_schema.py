"""Initial schema: sites, versioned reference points, calibrations, nodes, sessions, keys,
poses, range measurements, engine checkpoints and calibration runs.

Revision ID: 0001
Revises:
Create Date: 2026-12-22
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:

    op.create_table(
        "api_keys",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=128), nullable=False),
        sa.Column("prefix", sa.String(length=32), nullable=False),
        sa.Column("key_hash", sa.String(length=128), nullable=False),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("created_by", sa.String(length=128), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_used_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_keys")),
        sa.UniqueConstraint("prefix", name=op.f("uq_api_keys_prefix")),
    )
    op.create_table(
        "sites",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("outline", sa.JSON(), nullable=True),
        sa.Column("calibration_points", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_sites")),
        sa.UniqueConstraint("name", name=op.f("uq_sites_name")),
    )
    op.create_table(
        "calibration_documents",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("site_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(length=128), nullable=False),
        sa.Column("method", sa.String(length=16), nullable=False),
        sa.Column("document", sa.JSON(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("author", sa.String(length=128), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["site_id"],
            ["sites.id"],
            name=op.f("fk_calibration_documents_site_id_sites"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_calibration_documents")),
    )
    with op.batch_alter_table("calibration_documents", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_calibration_documents_site_id_created_at"),
            ["site_id", "created_at"],
            unique=False,
        )

    op.create_table(
        "nodes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("site_id", sa.Integer(), nullable=True),
        sa.Column("token_hash", sa.String(length=128), nullable=True),
        sa.Column("token_created_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("heading_deg", sa.Float(), nullable=True),
        sa.Column("initial_x_mm", sa.Float(), nullable=True),
        sa.Column("initial_y_mm", sa.Float(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_seen_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["site_id"], ["sites.id"], name=op.f("fk_nodes_site_id_sites"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_nodes")),
        sa.UniqueConstraint("name", name=op.f("uq_nodes_name")),
    )
    op.create_table(
        "reference_revisions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("site_id", sa.Integer(), nullable=False),
        sa.Column("ref_id", sa.String(length=64), nullable=False),
        sa.Column("revision", sa.Integer(), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=8), nullable=False),
        sa.Column("x_mm", sa.Float(), nullable=False),
        sa.Column("y_mm", sa.Float(), nullable=False),
        sa.Column("facing_deg", sa.Float(), nullable=True),
        sa.Column("width_mm", sa.Float(), nullable=True),
        sa.Column("radius_mm", sa.Float(), nullable=True),
        sa.Column("deleted", sa.Boolean(), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("author", sa.String(length=128), nullable=True),
        sa.Column("note", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["site_id"],
            ["sites.id"],
            name=op.f("fk_reference_revisions_site_id_sites"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_reference_revisions")),
        sa.UniqueConstraint(
            "site_id",
            "ref_id",
            "revision",
            name=op.f("uq_reference_revisions_site_id_ref_id_revision"),
        ),
    )
    with op.batch_alter_table("reference_revisions", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_reference_revisions_site_id_created_at"),
            ["site_id", "created_at"],
            unique=False,
        )

    op.create_table(
        "calibration_applications",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("site_id", sa.Integer(), nullable=False),
        sa.Column("calibration_id", sa.Integer(), nullable=True),
        sa.Column("author", sa.String(length=128), nullable=True),
        sa.Column("applied_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["calibration_id"],
            ["calibration_documents.id"],
            name=op.f("fk_calibration_applications_calibration_id_calibration_documents"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["site_id"],
            ["sites.id"],
            name=op.f("fk_calibration_applications_site_id_sites"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_calibration_applications")),
    )
    with op.batch_alter_table("calibration_applications", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_calibration_applications_site_id_id"), ["site_id", "id"], unique=False
        )

    op.create_table(
        "calibration_runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("site_id", sa.Integer(), nullable=False),
        sa.Column("node_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("current_point", sa.String(length=64), nullable=True),
        sa.Column("scans", sa.Integer(), nullable=False),
        sa.Column("points", sa.JSON(), nullable=False),
        sa.Column("result_calibration_id", sa.Integer(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("author", sa.String(length=128), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["node_id"],
            ["nodes.id"],
            name=op.f("fk_calibration_runs_node_id_nodes"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["result_calibration_id"],
            ["calibration_documents.id"],
            name=op.f("fk_calibration_runs_result_calibration_id_calibration_documents"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["site_id"],
            ["sites.id"],
            name=op.f("fk_calibration_runs_site_id_sites"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_calibration_runs")),
    )
    with op.batch_alter_table("calibration_runs", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_calibration_runs_site_id_started_at"),
            ["site_id", "started_at"],
            unique=False,
        )

    op.create_table(
        "engine_checkpoints",
        sa.Column("node_id", sa.Integer(), nullable=False),
        sa.Column("state", sa.JSON(), nullable=False),
        sa.Column("state_version", sa.Integer(), nullable=False),
        sa.Column("revolution", sa.Integer(), nullable=False),
        sa.Column("t_us", sa.BigInteger(), nullable=False),
        sa.Column("calibration_id", sa.Integer(), nullable=True),
        sa.Column("owner", sa.String(length=128), nullable=False),
        sa.Column("saved_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["calibration_id"],
            ["calibration_documents.id"],
            name=op.f("fk_engine_checkpoints_calibration_id_calibration_documents"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["node_id"],
            ["nodes.id"],
            name=op.f("fk_engine_checkpoints_node_id_nodes"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("node_id", name=op.f("pk_engine_checkpoints")),
    )
    op.create_table(
        "node_sessions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("node_id", sa.Integer(), nullable=False),
        sa.Column("gateway", sa.String(length=128), nullable=False),
        sa.Column("remote", sa.String(length=128), nullable=True),
        sa.Column("protocol", sa.String(length=16), nullable=True),
        sa.Column("firmware", sa.String(length=64), nullable=True),
        sa.Column("connected_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("disconnected_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("close_code", sa.Integer(), nullable=True),
        sa.Column("close_reason", sa.String(length=256), nullable=True),
        sa.Column("frames", sa.BigInteger(), nullable=False),
        sa.Column("duplicate_frames", sa.BigInteger(), nullable=False),
        sa.Column("missing_frames", sa.BigInteger(), nullable=False),
        sa.Column("bad_frames", sa.BigInteger(), nullable=False),
        sa.Column("packets", sa.BigInteger(), nullable=False),
        sa.Column("checksum_errors", sa.BigInteger(), nullable=False),
        sa.Column("bytes", sa.BigInteger(), nullable=False),
        sa.Column("revolutions", sa.BigInteger(), nullable=False),
        sa.ForeignKeyConstraint(
            ["node_id"],
            ["nodes.id"],
            name=op.f("fk_node_sessions_node_id_nodes"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_node_sessions")),
    )
    with op.batch_alter_table("node_sessions", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_node_sessions_node_id_connected_at"),
            ["node_id", "connected_at"],
            unique=False,
        )

    op.create_table(
        "poses",
        sa.Column("id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), nullable=False),
        sa.Column("node_id", sa.Integer(), nullable=False),
        sa.Column("site_id", sa.Integer(), nullable=True),
        sa.Column("t_us", sa.BigInteger(), nullable=False),
        sa.Column("node_t_s", sa.Float(), nullable=True),
        sa.Column("revolution", sa.Integer(), nullable=False),
        sa.Column("x_mm", sa.Float(), nullable=True),
        sa.Column("y_mm", sa.Float(), nullable=True),
        sa.Column("heading_deg", sa.Float(), nullable=True),
        sa.Column("sigma_mm", sa.Float(), nullable=True),
        sa.Column("cov_xx", sa.Float(), nullable=True),
        sa.Column("cov_xy", sa.Float(), nullable=True),
        sa.Column("cov_yy", sa.Float(), nullable=True),
        sa.Column("residual_rms_mm", sa.Float(), nullable=True),
        sa.Column("refs_used", sa.JSON(), nullable=False),
        sa.Column("quality", sa.String(length=16), nullable=False),
        sa.ForeignKeyConstraint(
            ["node_id"], ["nodes.id"], name=op.f("fk_poses_node_id_nodes"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["site_id"], ["sites.id"], name=op.f("fk_poses_site_id_sites"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_poses")),
    )
    with op.batch_alter_table("poses", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_poses_node_id_t_us_id"), ["node_id", "t_us", "id"], unique=False
        )

    op.create_table(
        "range_measurements",
        sa.Column("id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), nullable=False),
        sa.Column("node_id", sa.Integer(), nullable=False),
        sa.Column("t_us", sa.BigInteger(), nullable=False),
        sa.Column("ref_id", sa.String(length=64), nullable=False),
        sa.Column("used", sa.Boolean(), nullable=False),
        sa.Column("reason", sa.String(length=24), nullable=True),
        sa.Column("detail", sa.String(length=256), nullable=True),
        sa.Column("range_mm", sa.Float(), nullable=True),
        sa.Column("x2_angle_deg", sa.Float(), nullable=True),
        sa.Column("sigma_mm", sa.Float(), nullable=True),
        sa.Column("residual_mm", sa.Float(), nullable=True),
        sa.Column("n_samples", sa.Integer(), nullable=True),
        sa.ForeignKeyConstraint(
            ["node_id"],
            ["nodes.id"],
            name=op.f("fk_range_measurements_node_id_nodes"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_range_measurements")),
    )
    with op.batch_alter_table("range_measurements", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_range_measurements_node_id_t_us"), ["node_id", "t_us"], unique=False
        )
        batch_op.create_index(batch_op.f("ix_range_measurements_t_us"), ["t_us"], unique=False)


def downgrade() -> None:

    with op.batch_alter_table("range_measurements", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_range_measurements_t_us"))
        batch_op.drop_index(batch_op.f("ix_range_measurements_node_id_t_us"))

    op.drop_table("range_measurements")
    with op.batch_alter_table("poses", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_poses_node_id_t_us_id"))

    op.drop_table("poses")
    with op.batch_alter_table("node_sessions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_node_sessions_node_id_connected_at"))

    op.drop_table("node_sessions")
    op.drop_table("engine_checkpoints")
    with op.batch_alter_table("calibration_runs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_calibration_runs_site_id_started_at"))

    op.drop_table("calibration_runs")
    with op.batch_alter_table("calibration_applications", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_calibration_applications_site_id_id"))

    op.drop_table("calibration_applications")
    with op.batch_alter_table("reference_revisions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_reference_revisions_site_id_created_at"))

    op.drop_table("reference_revisions")
    op.drop_table("nodes")
    with op.batch_alter_table("calibration_documents", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_calibration_documents_site_id_created_at"))

    op.drop_table("calibration_documents")
    op.drop_table("sites")
    op.drop_table("api_keys")
