# Sourced by scripts/demo.sh and scripts/test.sh:  need_debs WHO PACKAGE...
#
# Makes sure the Debian/Ubuntu packages a script needs are installed. Missing ones are installed with
# apt-get as root (or with a sudo that needs no password); otherwise the script stops with one line that
# says the command to run. Elsewhere than Debian/Ubuntu (no dpkg-query) nothing is checked.
need_debs() {
  local who=$1
  shift
  command -v dpkg-query >/dev/null 2>&1 || return 0
  local missing=() pkg
  for pkg in "$@"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
  done
  [ ${#missing[@]} -eq 0 ] && return 0
  local sudo=""
  if [ "$(id -u)" != 0 ]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
      sudo="sudo -n"
    else
      echo "$who needs Debian packages that are missing here; install them with: sudo apt-get install -y ${missing[*]}" >&2
      exit 1
    fi
  fi
  echo "$who: installing ${missing[*]} with apt-get..." >&2
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
}
