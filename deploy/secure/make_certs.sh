#!/usr/bin/env bash
# Make a certificate authority and one certificate per role for the secure profile (mutual TLS).
# The run's router identifies each client by its certificate's common name (CN) and applies the
# access-control policy of camless/secure.py (deploy/secure/README.md):
#   router     the run's router (the launcher)

#   engine, scheduler, actuator   the roles (every actuator shares the CN "actuator")
#   operator   a person or script allowed to send timing strategies
# Usage: deploy/secure/make_certs.sh DIR [EXTRA_CN ...]   (EXTRA_CN: more client certificates, e.g. for tests)
set -euo pipefail
dir=${1:?usage: make_certs.sh DIR [EXTRA_CN ...]}
shift
mkdir -p "$dir"
cd "$dir"
openssl req -x509 -newkey rsa:2048 -nodes -keyout ca.key -out ca.pem -days 365 -subj "/CN=camless-ca" 2>/dev/null
for cn in router engine scheduler actuator operator "$@"; do
  openssl req -newkey rsa:2048 -nodes -keyout "$cn.key" -out "$cn.csr" -subj "/CN=$cn" 2>/dev/null
  printf "subjectAltName=DNS:localhost,IP:127.0.0.1\n" > "$cn.ext"
  openssl x509 -req -in "$cn.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$cn.pem" -days 365 -extfile "$cn.ext" 2>/dev/null
  rm -f "$cn.csr" "$cn.ext"
done
chmod 600 ./*.key
echo "certificates in $dir: ca.pem and $(ls ./*.pem | grep -v ca.pem | xargs -n1 basename | tr '\n' ' ')"
