"""Every internal link of the built site points at a page that exists, and at an anchor that exists.

    python docs/check_links.py docs/_build/html

External links (http, https, mailto) are not followed: the build reaches no other site. Exit status
1, listing each broken link (page, target), when any is broken.
"""

from __future__ import annotations

import html.parser
import pathlib
import sys
import urllib.parse


class _Page(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.links: list[str] = []
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for key in ("id", "name") if tag == "a" else ("id",):
            if a.get(key):
                self.ids.add(a[key])
        for key in ("href", "src"):
            if a.get(key) and tag in ("a", "img", "link", "script", "source"):
                self.links.append(a[key])


def parse(path: pathlib.Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8", errors="replace"))
    return page


def broken_links(site: pathlib.Path) -> list[tuple[str, str]]:
    site = site.resolve()
    pages = {p.resolve(): parse(p) for p in site.rglob("*.html")}
    bad = []
    for path, page in sorted(pages.items()):
        for link in page.links:
            url = urllib.parse.urlsplit(link)
            if url.scheme or url.netloc or link.startswith("//"):
                continue
            target = (path.parent / urllib.parse.unquote(url.path)).resolve() if url.path else path
            if target.is_dir():
                target = target / "index.html"
            if not target.exists():
                bad.append((str(path.relative_to(site)), link))
                continue
            if url.fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else parse(target).ids
                if urllib.parse.unquote(url.fragment) not in ids:
                    bad.append((str(path.relative_to(site)), link))
    return bad


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python docs/check_links.py SITE_FOLDER", file=sys.stderr)
        return 2
    site = pathlib.Path(argv[0])
    if not site.is_dir():
        print(f"{site}: no such folder (build the site first: make docs)", file=sys.stderr)
        return 2
    bad = broken_links(site)
    for page, link in bad:
        print(f"{page}: broken internal link {link}")
    n = len(list(site.rglob("*.html")))
    print(f"{n} pages, {len(bad)} broken internal links")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
