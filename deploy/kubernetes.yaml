# driftless on Kubernetes: a ConfigMap with the server's TOML, a Deployment that serves
# TLS and checks vehicle tokens itself (the Secrets: deploy/README.md), whose probes use
# /healthz and /readyz over HTTPS, and a Service for gRPC and HTTP; the session store
# (a Redis StatefulSet, or a managed Redis: deploy/README.md); the gateway (HAProxy,
# consistent hashing on the vehicle id over the pods of a headless Service, each pod
# health-checked through grpc.health.v1); a PodDisruptionBudget and a
# HorizontalPodAutoscaler. A vehicle's session lives in one replica and in the store:
# when its replica goes, the gateway sends it to another, which continues it.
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
    # tokens for this service only: one the same issuer signed for another is refused
    jwt_audience = "driftless"
    requests_per_identity_s = 200
    request_burst = 400
    # the session store: every session's snapshot each second, so that another replica
    # continues a vehicle whose replica went (docs/service.md, "Resume protocol")
    store_url = "redis://driftless-store:6379/0"
    snapshot_every_s = 1.0
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: driftless
  labels:
    app.kubernetes.io/name: driftless
spec:
  replicas: 3
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 1
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: driftless
  template:
    metadata:
      labels:
        app.kubernetes.io/name: driftless
    spec:
      # a drain takes at most max(shutdown_delay_s, its writes) + shutdown_grace_s:
      # 20 + 20 s here (docs/service.md, "Configuration")
      terminationGracePeriodSeconds: 45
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
---
# Voluntary disruptions (node drains, upgrades) take one replica at a time: its vehicles
# move through the gateway and continue from the store.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: driftless
  labels:
    app.kubernetes.io/name: driftless
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: driftless
---
# CPU is what a vehicle costs (docs/scaling.md): scale on it, slowly down, so that
# vehicles do not move back and forth.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: driftless
  labels:
    app.kubernetes.io/name: driftless
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: driftless
  minReplicas: 3
  maxReplicas: 200
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 60
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Percent
          value: 10
          periodSeconds: 60
---
# The session store: one Redis for a small fleet (snapshots expire with the sessions;
# calibrations are kept in its append-only file). For a large fleet point store_url at
# a managed Redis or a Redis Cluster instead (deploy/README.md, docs/scaling.md).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: driftless-store
  labels:
    app.kubernetes.io/name: driftless-store
spec:
  serviceName: driftless-store
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: driftless-store
  template:
    metadata:
      labels:
        app.kubernetes.io/name: driftless-store
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        fsGroup: 999
      containers:
        - name: redis
          image: redis:7.0
          args: ["--appendonly", "yes", "--save", "", "--maxmemory-policy", "volatile-lru"]
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
---
apiVersion: v1
kind: Service
metadata:
  name: driftless-store
  labels:
    app.kubernetes.io/name: driftless-store
spec:
  selector:
    app.kubernetes.io/name: driftless-store
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
# The gateway's HAProxy configuration: deploy/haproxy.cfg with TLS on both sides and the
# replicas found through the headless Service's DNS (SRV records of its grpc port).
apiVersion: v1
kind: ConfigMap
metadata:
  name: driftless-gateway
  labels:
    app.kubernetes.io/name: driftless-gateway
data:
  haproxy.cfg: |
    global
      log stdout format raw local0 notice
    resolvers k8s
      parse-resolv-conf
      hold valid 5s
    defaults
      mode http
      log global
      option dontlognull
      timeout connect 2s
      timeout client 1h
      timeout server 1h
      timeout check 500ms
    frontend vehicles
      bind :50051 ssl crt /etc/driftless-tls/tls.pem alpn h2
      default_backend replicas
    backend replicas
      balance hdr(x-vehicle-id)
      hash-type consistent
      retry-on conn-failure empty-response
      option redispatch
      option tcp-check
      # the grpc.health.v1 check of deploy/haproxy.cfg over TLS (:scheme https, 0x87)
      tcp-check connect ssl alpn h2
      tcp-check send-binary 505249202a20485454502f322e300d0a0d0a534d0d0a0d0a00000004000000000000004b0104000000018387041c2f677270632e6865616c74682e76312e4865616c74682f436865636b01096c6f63616c686f73740f10106170706c69636174696f6e2f677270630002746508747261696c6572730000050001000000010000000000
      tcp-check expect binary 00000000020801
      default-server check inter 500ms fall 1 rise 2 ssl verify required ca-file /etc/driftless-tls/ca.crt alpn h2 resolvers k8s init-addr none
      server-template pod 200 _grpc._tcp.driftless-pods.default.svc.cluster.local
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: driftless-gateway
  labels:
    app.kubernetes.io/name: driftless-gateway
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: driftless-gateway
  template:
    metadata:
      labels:
        app.kubernetes.io/name: driftless-gateway
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 99
      containers:
        - name: haproxy
          image: haproxy:2.6
          args: ["-f", "/usr/local/etc/haproxy/haproxy.cfg"]
          ports:
            - name: grpc
              containerPort: 50051
          readinessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 5
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /usr/local/etc/haproxy
              readOnly: true
            - name: tls
              mountPath: /etc/driftless-tls
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: driftless-gateway
        - name: tls
          secret:
            secretName: driftless-gateway-tls
---
apiVersion: v1
kind: Service
metadata:
  name: driftless-gateway
  labels:
    app.kubernetes.io/name: driftless-gateway
spec:
  type: LoadBalancer
  selector:
    app.kubernetes.io/name: driftless-gateway
  ports:
    - name: grpc
      port: 443
      targetPort: grpc
