#!/usr/bin/env bash
# Generate a roverguard Zenoh CA, the router's server certificate and one client
# certificate per identity (common name = identity), with the openssl CLI.
#
#   deploy/zenoh/gen-certs.sh OUT_DIR [ROUTER_HOST ...]
#
# ROUTER_HOST: the names and addresses clients use in tls/<host>:7447 (checked by
# verify_name_on_connect); default: localhost 127.0.0.1. IDENTITIES (environment)
# overrides the client identities; DAYS the validity (default 365).
# Writes OUT_DIR/{ca,router,<identity>}.{pem,key}; keys are mode 0600. Keep ca.key
# offline: it is only needed to issue certificates.
set -euo pipefail

out="${1:?usage: gen-certs.sh OUT_DIR [ROUTER_HOST ...]}"
shift
hosts=("$@")
[ ${#hosts[@]} -gt 0 ] || hosts=(localhost 127.0.0.1)
identities=${IDENTITIES:-"controller gateway vehicle operator"}
days=${DAYS:-365}

mkdir -p "$out"
umask 077

san=""
for host in "${hosts[@]}"; do
  if [[ "$host" =~ ^[0-9.]+$ || "$host" == *:* ]]; then
    san+="${san:+,}IP:${host}"
  else
    san+="${san:+,}DNS:${host}"
  fi
done

key() {  # EC P-256 private key in PKCS#8 PEM
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

leaf() {  # leaf NAME CN EXTENSIONS
  local name="$1" cn="$2" ext="$3"
  key "$out/$name.key"
  openssl req -new -key "$out/$name.key" -subj "/CN=$cn" -out "$out/$name.csr"
  printf '%b' "$ext" >"$out/$name.ext"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -set_serial "0x$(openssl rand -hex 16)" -days "$days" -sha256 \
    -extfile "$out/$name.ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$out/$name.ext"
  chmod 0644 "$out/$name.pem"
}

key "$out/ca.key"
openssl req -x509 -new -key "$out/ca.key" -subj "/CN=roverguard-zenoh-ca" -days "$days" \
  -sha256 -addext "basicConstraints=critical,CA:TRUE" \
  -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$out/ca.pem"
chmod 0644 "$out/ca.pem"

common="basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
leaf router "${hosts[0]}" "${common}extendedKeyUsage=serverAuth\nsubjectAltName=${san}\n"
for identity in $identities; do
  leaf "$identity" "$identity" "${common}extendedKeyUsage=clientAuth\n"
done
echo "certificates in $out: ca.pem router.pem ${identities// /.pem }.pem"
