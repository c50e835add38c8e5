# kubectl apply -k deploy/k8s   (after creating the fuzzynav-token Secret, see configmap.yaml)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - learner.yaml
  - actor.yaml
