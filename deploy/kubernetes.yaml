# driftless on Kubernetes: a ConfigMap with the server's TOML, a Deployment that serves
# TLS and checks vehicle tokens itself (the Secrets: deploy/README.md), whose probes use
# /healthz and /readyz over HTTPS, and a Service for gRPC and HTTP.
# A vehicle's session lives in one replica: route each vehicle's streams to the same
# pod (deploy/README.md).
apiVersion: v1
kind: ConfigMap
metadata:
  name: driftless
  labels:
    app.kubernetes.io/name: driftless
data:
  driftless.toml: |
    grpc_addr = "0.0.0.0:50051"
    http_addr = "0.0.0.0:8080"
    default_source = "evc-mamba"
    models = "/opt/driftless/models"
    backend = "native"
    onnxruntime = "/opt/driftless/lib/libonnxruntime.so.1.31.1"
    max_sessions = 500
    idle_timeout_s = 120.0
    shutdown_grace_s = 20.0
    # the replicas share the snapshots' HMAC keys, so that a vehicle's snapshot taken
    # on one continues on another (the Secret: deploy/README.md)
    snapshot_keys_file = "/etc/driftless-keys/snapshot.keys"
    # TLS on both ports, and a token per vehicle (deploy/README.md, "TLS and tokens")
    tls_cert_file = "/etc/driftless-tls/tls.crt"
    tls_key_file = "/etc/driftless-tls/tls.key"
    jwks_file = "/etc/driftless-jwks/jwks.json"
    requests_per_identity_s = 200
    request_burst = 400
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: driftless
  labels:
    app.kubernetes.io/name: driftless
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: driftless
  template:
    metadata:
      labels:
        app.kubernetes.io/name: driftless
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: driftless
          image: driftless:0.1.0
          args: ["serve", "--config", "/etc/driftless/driftless.toml"]
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: http
              containerPort: 8080
              protocol: TCP
          env:
            - name: RUST_LOG
              value: info
          # the kubelet's gRPC probes speak no TLS: the HTTP port's health over HTTPS
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
              scheme: HTTPS
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
              scheme: HTTPS
            initialDelaySeconds: 5
            periodSeconds: 10
          startupProbe:
            httpGet:
              path: /readyz
              port: http
              scheme: HTTPS
            failureThreshold: 30
            periodSeconds: 2
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/driftless
              readOnly: true
            - name: snapshot-keys
              mountPath: /etc/driftless-keys
              readOnly: true
            - name: tls
              mountPath: /etc/driftless-tls
              readOnly: true
            - name: jwks
              mountPath: /etc/driftless-jwks
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: driftless
        - name: snapshot-keys
          secret:
            secretName: driftless-snapshot-keys
        - name: tls
          secret:
            secretName: driftless-tls
        - name: jwks
          secret:
            secretName: driftless-jwks
---
apiVersion: v1
kind: Service
metadata:
  name: driftless
  labels:
    app.kubernetes.io/name: driftless
spec:
  selector:
    app.kubernetes.io/name: driftless
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: http
      port: 8080
      targetPort: http
---
# The gateway hashes on the vehicle id (a header the vehicle sends); a headless service
# lets it see every pod.
apiVersion: v1
kind: Service
metadata:
  name: driftless-pods
  labels:
    app.kubernetes.io/name: driftless
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: driftless
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
