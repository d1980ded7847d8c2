# The polyc image: nothing but the binary, its shared libraries and the loader, as
# assembled by deploy/build-images.sh (run that; this file expects its rootfs/).
FROM scratch
COPY rootfs/ /
ENV RUST_LOG=info,zenoh=warn
WORKDIR /
ENTRYPOINT ["/bin/polyc"]
CMD ["--help"]
