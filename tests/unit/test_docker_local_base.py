"""docker/local_base.py without Docker: the Debian mirror read from apt's sources (one-line and
deb822), this machine's pip options rewritten for the build (files copied, local indexes served),
the loopback file server confined to the folders it serves, the base image's tag."""

from __future__ import annotations

import sys
import threading
import urllib.error
import urllib.request

import pytest
from testkit import ROOT

sys.path.insert(0, str(ROOT / "docker"))

import local_base  # noqa: E402


def test_apt_mirror_from_one_line_and_deb822_sources(tmp_path):
    etc = tmp_path / "apt"
    (etc / "sources.list.d").mkdir(parents=True)
    (etc / "sources.list").write_text("# nothing here\ndeb-src http://src.example/debian bookworm main\n")
    (etc / "sources.list.d" / "a.sources").write_text(
        "Types: deb\nURIs: http://other.example/debian\nSuites: trixie\nComponents: main\n\n"
        "Enabled: no\nTypes: deb\nURIs: http://off.example/debian\nSuites: bookworm\nComponents: main\n\n"
        "Types: deb deb-src\nURIs: http://mirror.example/debian\nSuites: bookworm bookworm-updates\n"
        "Components: main contrib\n")
    assert local_base.apt_mirror("bookworm", etc) == "http://mirror.example/debian"
    (etc / "sources.list").write_text("deb [signed-by=/k.gpg] http://line.example/debian bookworm main\n")
    assert local_base.apt_mirror("bookworm", etc) == "http://line.example/debian"
    with pytest.raises(local_base.BuildError, match="no apt source"):
        local_base.apt_mirror("sid", etc)


def test_pip_config_files_are_copied_and_local_indexes_served(tmp_path):
    (tmp_path / "idx" / "simple").mkdir(parents=True)
    (tmp_path / "wheels").mkdir()
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    conf = {"global": {"cert": str(ca), "extra-index-url": f"file://{tmp_path}/idx/simple https://pkgs.example/simple",
                       "find-links": str(tmp_path / "wheels"), "timeout": "60"},
            "install": {"no-binary": ":none:"}}
    text, copies, serve = local_base.rewrite_pip_config(conf, "http://127.0.0.1:9", "/etc/x")
    assert copies == {"/etc/x/0-ca.pem": str(ca)}
    assert serve == sorted([str(tmp_path / "idx"), str(tmp_path / "wheels")])
    assert f"extra-index-url = http://127.0.0.1:9{tmp_path}/idx/simple/ https://pkgs.example/simple" in text
    assert f"find-links = http://127.0.0.1:9{tmp_path}/wheels/" in text
    assert "cert = /etc/x/0-ca.pem" in text and "timeout = 60" in text and "[install]\nno-binary = :none:" in text


def test_loopback_file_server_serves_only_the_named_folders(tmp_path):
    (tmp_path / "served").mkdir()
    (tmp_path / "served" / "a.whl").write_bytes(b"wheel")
    (tmp_path / "secret.txt").write_text("no")
    srv = local_base._LoopbackFiles(("127.0.0.1", 0), local_base._handler([str(tmp_path / "served")]))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        assert urllib.request.urlopen(f"{base}{tmp_path}/served/a.whl", timeout=10).read() == b"wheel"
        for path in (f"{tmp_path}/secret.txt", f"{tmp_path}/served/../secret.txt", "/etc/hostname"):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(base + path, timeout=10)
            assert e.value.code == 404
    finally:
        srv.shutdown()
        srv.server_close()


def test_base_tag_names_the_recipe():
    tag = local_base.base_tag()
    assert tag.startswith("mrslam-local-base:bookworm-") and len(tag.rsplit("-", 1)[1]) == 12
    assert tag == local_base.base_tag()
