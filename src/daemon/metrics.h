// robocsed's Prometheus endpoint (--metrics-bind; every metric is in
// schemas/metrics.md): an HTTP server, prometheus-cpp's pull exposer, that
// answers GET /metrics in the Prometheus text format. The figures are read
// at each scrape from what the daemon already keeps for the stats op (the
// Server's per-op counters and latency histograms, the Service, the Store,
// the online trainer); the endpoint counts nothing itself.
//
// Only robocsed links prometheus-cpp: this header names none of its types.
//
// Thread-safety: scrapes run on the exposer's own threads, so every source
// is read from them while the daemon serves; Server, Service and Store are
// thread-safe, and MetricsSources::training must be too.
#pragma once

#include <functional>
#include <memory>
#include <optional>
#include <string>

#include "robocse/online.h"
#include "robocse/status.h"

namespace robocse {

class Server;
class Store;

struct MetricsSources {
  // Required, not owned, must outlive the endpoint. server->service() must
  // not be null (a Server made by Server::Start).
  Server* server = nullptr;
  Store* store = nullptr;
  // The online trainer's figures, their counters cumulative since the
  // daemon started; empty (no training metrics) when no trainer runs.
  std::function<OnlineStats()> training;
};

// OK when `bind` is HOST:PORT with HOST an IPv4 address (127.0.0.1) or a
// bracketed IPv6 address ([::1]) and PORT in 0..65535 (0: a free port);
// InvalidArgument saying what is wrong otherwise.
Status CheckMetricsBind(const std::string& bind);

class MetricsEndpoint {
 public:
  // Serves the metrics of `sources` on `bind` (see CheckMetricsBind).
  // InvalidArgument for a malformed bind or missing source, IOError when
  // the address cannot be bound (in use, not this machine's).
  static Result<std::unique_ptr<MetricsEndpoint>> Start(const std::string& bind, MetricsSources sources);
  // Stops serving; a scrape in progress finishes first.
  ~MetricsEndpoint();

  MetricsEndpoint(const MetricsEndpoint&) = delete;
  MetricsEndpoint& operator=(const MetricsEndpoint&) = delete;

  // http://HOST:PORT/metrics with the port actually bound.
  const std::string& url() const { return url_; }

 private:
  struct Impl;
  explicit MetricsEndpoint(std::unique_ptr<Impl> impl, std::string url);
  std::unique_ptr<Impl> impl_;
  const std::string url_;
};

}  // namespace robocse
