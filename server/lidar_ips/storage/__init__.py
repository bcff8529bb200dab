"""The gateway's database: tables, the async engine, queries, the batched writer."""
