#!/usr/bin/env bash
# make-certs.sh — a lab certificate authority and one certificate per host, for Zenoh TLS / mTLS.
#
#   deploy/zenoh/make-certs.sh [-o DIR] [-d DAYS] [-f] NAME[=SAN,SAN,...] ...
#
#   NAME   the certificate's common name (CN): the router ("router") or a host/role ("controller",
#          "lab-pc-3", ...). With mTLS the router sees it and the ACL may match it (cert_common_names).
#   SAN    subject alternative names, "DNS:host.lab" or "IP:10.0.0.5". A client checks the router's
#          certificate against the address it connects to (tls/10.0.0.5:7447 needs IP:10.0.0.5), so the
#          router's certificate must list every name and address clients use. Default SANs for every
#          certificate: DNS:NAME, DNS:localhost, IP:127.0.0.1.
#   -o DIR output directory (default secrets/zenoh/certs), created mode 0700; keys are written 0600.
#   -d     validity in days (default 825); -f re-issue a NAME that already has a certificate.
#
# The CA (DIR/ca.pem, DIR/ca-key.pem) is made once and reused: re-running adds hosts. Keep ca-key.pem
# off the lab hosts (only ca.pem is distributed). Keys are ECDSA P-256 in PKCS#8 (what rustls reads).
#
# Example: the router on lab host 10.0.0.2, two agent hosts:
#   deploy/zenoh/make-certs.sh router=DNS:zenoh.lab,IP:10.0.0.2 controller plant monitor
set -euo pipefail

out="secrets/zenoh/certs"
days=825
force=0
usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-2}"; }
while getopts "o:d:fh" opt; do
  case "$opt" in
    o) out="$OPTARG" ;;
    d) days="$OPTARG" ;;
    f) force=1 ;;
    h) usage 0 ;;
    *) usage 2 ;;
  esac
done
shift $((OPTIND - 1))
[ "$#" -ge 1 ] || { echo "make-certs.sh: name at least one certificate (e.g. router)" >&2; usage 2; }
case "$days" in ''|*[!0-9]*) echo "make-certs.sh: -d DAYS must be a positive integer, got '$days'" >&2; exit 2 ;; esac

umask 077
mkdir -p "$out"
chmod 700 "$out"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

if [ ! -f "$out/ca.pem" ]; then
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca-key.pem" 2>/dev/null
  cat >"$tmp/ca.ext" <<'EOF'
[req]
distinguished_name = dn
x509_extensions = v3_ca
prompt = no
[dn]
CN = twotank-lab CA
O = twotank-lab
[v3_ca]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EOF
  openssl req -new -x509 -key "$out/ca-key.pem" -days "$((days * 2))" -config "$tmp/ca.ext" \
    -out "$out/ca.pem"
  echo "made CA        $out/ca.pem (key $out/ca-key.pem: keep it off the lab hosts)"
fi

for spec in "$@"; do
  name="${spec%%=*}"
  extra=""
  [ "$spec" != "$name" ] && extra="${spec#*=}"
  case "$name" in ''|*[!A-Za-z0-9._-]*) echo "make-certs.sh: bad name '$name' (letters, digits, . _ -)" >&2; exit 2 ;; esac
  if [ -f "$out/$name.pem" ] && [ "$force" -eq 0 ]; then
    echo "kept           $out/$name.pem (exists; -f to re-issue)"
    continue
  fi
  sans="DNS:$name,DNS:localhost,IP:127.0.0.1"
  [ -n "$extra" ] && sans="$sans,$extra"
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$name-key.pem" 2>/dev/null
  openssl req -new -key "$out/$name-key.pem" -subj "/CN=$name/O=twotank-lab" -out "$tmp/$name.csr"
  cat >"$tmp/$name.ext" <<EOF
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature, keyEncipherment
extendedKeyUsage = serverAuth, clientAuth
subjectAltName = $sans
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
EOF
  openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
    -CAcreateserial -CAserial "$tmp/ca.srl" -days "$days" -extfile "$tmp/$name.ext" \
    -out "$out/$name.pem" 2>/dev/null
  openssl verify -CAfile "$out/ca.pem" "$out/$name.pem" >/dev/null
  chmod 600 "$out/$name-key.pem"
  echo "made cert      $out/$name.pem  CN=$name  SAN=$sans"
done
