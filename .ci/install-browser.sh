#!/bin/sh
# Install a headless Chromium for the viewer's browser test when none is present.
# Debian ships chromium-headless-shell (bookworm-backports / trixie) and chromium;
# either works: the test launches the real binary with software WebGL (SwiftShader).
set -eu

find_browser() {
    for name in chromium-headless-shell chrome-headless-shell chromium chromium-browser; do
        for dir in /usr/lib/chromium-headless-shell /usr/lib/chromium /usr/bin; do
            if [ -x "$dir/$name" ] && [ ! -d "$dir/$name" ]; then
                echo "$dir/$name"
                return 0
            fi
        done
    done
    return 1
}

if path=$(find_browser); then
    echo "install-browser: found $path"
    exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-browser: no browser and no apt-get; install chromium by hand" >&2
    exit 1
fi

SUDO=""
if [ "$(id -u)" != "0" ]; then
    SUDO="sudo"
fi

export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
# The headless shell is smaller (no X11/GTK); fall back to the full browser.
if apt-cache show chromium-headless-shell >/dev/null 2>&1; then
    $SUDO apt-get install -y -qq --no-install-recommends chromium-headless-shell
else
    $SUDO apt-get install -y -qq --no-install-recommends chromium
fi

if path=$(find_browser); then
    echo "install-browser: installed $path"
else
    echo "install-browser: installation finished but no chromium binary was found" >&2
    exit 1
fi
