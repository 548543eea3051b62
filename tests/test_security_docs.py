"""docs/security.md holds the role table the access control is generated from (as ARCHITECTURE.md the keys)."""

from __future__ import annotations

from services.common import acl

from .conftest import ROOT


def test_the_role_table_in_docs_is_the_generated_one():
    text = (ROOT / "docs/security.md").read_text()
    begin = text.index("<!-- BEGIN GENERATED ROLE TABLE")
    body = text[text.index("\n", begin) + 1:text.index("<!-- END GENERATED ROLE TABLE")]
    assert body == acl.markdown_table(), (
        "docs/security.md's role table is stale: paste `python -m services.common.acl --markdown` between the markers")


def test_every_registry_name_is_a_role_an_alias_or_off_the_bus():
    # acl.roles_of raises on a name it cannot place: a typo in the registry would otherwise deny silently.
    from services.interfaces import topics

    for t in topics.TOPICS:
        acl.roles_of(t.publisher)
        for c in t.consumers:
            acl.roles_of(c)
