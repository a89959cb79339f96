"""docs/schema.md lists exactly the fields the schema declares."""

from pathlib import Path

from pbdata.schema import markdown_table


def test_schema_doc_table_matches_schema():
    """The field table in docs/schema.md equals the one rendered from pbdata.schema."""
    doc = (Path(__file__).parents[2] / "docs" / "schema.md").read_text()
    assert markdown_table() in doc, "regenerate with: python -c 'from pbdata.schema import markdown_table; print(markdown_table())'"
