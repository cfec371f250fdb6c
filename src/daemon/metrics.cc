#include "daemon/metrics.h"

#include <arpa/inet.h>
#include <prometheus/collectable.h>
#include <prometheus/exposer.h>
#include <prometheus/metric_family.h>

#include <charconv>
#include <deque>
#include <iterator>
#include <stdexcept>
#include <utility>
#include <vector>

#include "robocse/protocol.h"
#include "robocse/server.h"
#include "robocse/store.h"

namespace robocse {
namespace {

using prometheus::ClientMetric;
using prometheus::MetricFamily;
using prometheus::MetricType;

// The bounds of robocse_request_duration_seconds: powers of two
// microseconds, 2^3 (8 us) to 2^24 (16.8 s). Each is a bucket edge of the
// Server's histogram (LatencyCounts: four buckets per power of two), so the
// cumulative counts are exact.
constexpr int kFirstPowerOfTwo = 3, kLastPowerOfTwo = 24;
static_assert(4 * kLastPowerOfTwo <= LatencyCounts::kBuckets - 1,
              "the last bucket also holds slower requests");

// Builds the families of one exposition, in the order of schemas/metrics.md.
class Exposition {
 public:
  MetricFamily& Family(std::string name, std::string help, MetricType type) {
    families_.push_back(MetricFamily{std::move(name), std::move(help), type, {}});
    return families_.back();
  }

  void Counter(std::string name, std::string help, double value) {
    Family(std::move(name), std::move(help), MetricType::Counter).metric.push_back(CounterMetric(value, {}));
  }
  void Gauge(std::string name, std::string help, double value) {
    Family(std::move(name), std::move(help), MetricType::Gauge).metric.push_back(GaugeMetric(value, {}));
  }

  static ClientMetric CounterMetric(double value, std::vector<ClientMetric::Label> labels) {
    ClientMetric m;
    m.label = std::move(labels);
    m.counter.value = value;
    return m;
  }
  static ClientMetric GaugeMetric(double value, std::vector<ClientMetric::Label> labels) {
    ClientMetric m;
    m.label = std::move(labels);
    m.gauge.value = value;
    return m;
  }

  std::vector<MetricFamily> Take() {
    return std::vector<MetricFamily>(std::make_move_iterator(families_.begin()),
                                     std::make_move_iterator(families_.end()));
  }

 private:
  std::deque<MetricFamily> families_;  // a deque: Family()'s references stay valid
};

double D(uint64_t v) { return static_cast<double>(v); }

ClientMetric HistogramMetric(const LatencyCounts& latency, std::vector<ClientMetric::Label> labels) {
  ClientMetric m;
  m.label = std::move(labels);
  uint64_t cumulative = 0;
  int next = 0;  // the next bucket of `latency` to add
  for (int p = kFirstPowerOfTwo; p <= kLastPowerOfTwo; ++p) {
    // Buckets 0 .. 4p - 1 end at or below 2^p microseconds.
    for (; next < 4 * p; ++next) cumulative += latency.counts[next];
    m.histogram.bucket.push_back({cumulative, LatencyCounts::UpperBoundSeconds(4 * p - 1)});
  }
  for (; next < LatencyCounts::kBuckets; ++next) cumulative += latency.counts[next];
  m.histogram.sample_count = cumulative;  // the +Inf bucket
  m.histogram.sample_sum = latency.sum_seconds;
  return m;
}

std::vector<MetricFamily> Collect(const MetricsSources& src) {
  Exposition x;
  const ServerMetrics sm = src.server->metrics();
  const Result<protocol::StatsReply> stats = src.server->Stats();
  const StoreStats store = src.store->Stats();
  const Service& service = *src.server->service();

  // ---- requests
  auto op_name = [](int i) { return std::string(protocol::OpName(static_cast<protocol::Op>(i))); };
  auto for_each_op = [&](auto&& fn) {
    for (int i = 0; i < protocol::kOpCount; ++i) fn(op_name(i), sm.ops[i]);
    fn(std::string("undecoded"), sm.undecoded);
  };
  MetricFamily& requests =
      x.Family("robocse_requests_total", "Requests replied to, by op.", MetricType::Counter);
  for_each_op([&](const std::string& op, const OpMetrics& m) {
    requests.metric.push_back(Exposition::CounterMetric(D(m.requests), {{"op", op}}));
  });
  MetricFamily& errors = x.Family(
      "robocse_request_errors_total",
      "Requests replied to with an error, by op and error code (schemas/errors.md).", MetricType::Counter);
  for_each_op([&](const std::string& op, const OpMetrics& m) {
    for (int c = 1; c < kStatusCodeCount; ++c) {
      if (m.errors[c] == 0) continue;
      const std::string code(Status::WireCodeOf(static_cast<StatusCode>(c)));
      errors.metric.push_back(Exposition::CounterMetric(D(m.errors[c]), {{"code", code}, {"op", op}}));
    }
  });
  MetricFamily& duration = x.Family("robocse_request_duration_seconds",
                                    "Time the daemon took to handle a request, from the start of its handling (front end or worker) to its reply, by op.",
                                    MetricType::Histogram);
  for_each_op([&](const std::string& op, const OpMetrics& m) {
    duration.metric.push_back(HistogramMetric(m.latency, {{"op", op}}));
  });
  x.Gauge("robocse_requests_in_flight", "Requests handed to a worker or queued for one, not yet replied to.",
          D(sm.in_flight));
  x.Gauge("robocse_workers", "Worker threads answering requests.", sm.workers);

  // ---- store
  x.Gauge("robocse_store_observations", "Observations in the store (its last seq), kept across restarts.",
          D(store.observations));
  x.Counter("robocse_observations_ingested_total", "Observations stored since the daemon started.",
            D(store.observations_committed));
  x.Counter("robocse_observe_batches_total",
            "Observe batches stored since the daemon started (duplicates excluded).",
            D(store.batches_committed));
  x.Counter("robocse_observe_duplicate_batches_total",
            "Observe batches acknowledged again as duplicates of a stored (source, batch_id).",
            D(store.duplicates));
  x.Counter("robocse_store_commit_groups_total",
            "Synced RocksDB write batches of observations (group commits).", D(store.commit_groups));
  x.Counter("robocse_store_write_errors_total",
            "Failed store writes (after the first, every write is refused).", D(store.write_errors));
  x.Gauge("robocse_store_unique_triples", "Distinct triples observed.", D(store.unique_triples));
  x.Gauge("robocse_store_entities", "Entities in the store's vocabulary.", D(store.entities));
  x.Gauge("robocse_store_relations", "Relations in the store's vocabulary.", D(store.relations));
  x.Gauge("robocse_store_disk_bytes", "Bytes of the store on disk (SST and WAL files).",
          D(store.bytes_on_disk));
  x.Gauge("robocse_store_log_records", "Observations the raw log still holds (the rest is folded into the counts).",
          D(store.log_records));
  x.Gauge("robocse_store_log_start_seq", "The first seq the raw log holds.", D(store.log_start_seq));
  x.Counter("robocse_store_folds_total", "Retention passes that folded old log records into the counts.",
            D(store.folds));
  x.Counter("robocse_store_dedup_pruned_total", "(source, batch_id) records pruned past the dedup window.",
            D(store.dedup_pruned));

  // ---- snapshots
  if (stats.ok() && stats->version) {
    x.Gauge("robocse_snapshot_version", "Version of the latest snapshot, the one queries get by default.",
            D(*stats->version));
  }
  if (stats.ok()) {
    x.Gauge("robocse_snapshots_retained", "Snapshot versions retained for pinned queries.",
            D(stats->snapshots_retained));
    x.Gauge("robocse_snapshot_memory_bytes",
            "Memory of the retained snapshots and the spare tables a publish writes into.",
            D(stats->model_bytes));
  }
  x.Counter("robocse_snapshot_publishes_total",
            "Snapshots published since the daemon started (by the trainer and by restore).",
            D(service.publisher()->publishes()));
  x.Counter("robocse_snapshot_persist_failures_total",
            "Served snapshots whose write to the store failed (they stay served).",
            D(service.publisher()->persist_failures()));

  // ---- training
  if (src.training) {
    const OnlineStats t = src.training();
    x.Gauge("robocse_training_running", "1 while the online trainer's thread is alive.", t.running ? 1 : 0);
    x.Gauge("robocse_training_caught_up",
            "1 when nothing is pending: every observation trained on and replay consolidation done.",
            t.caught_up ? 1 : 0);
    x.Counter("robocse_training_steps_total", "Online training steps.", D(t.steps));
    x.Counter("robocse_training_updates_total",
              "SGD updates: one positive or negative triple's gradient step each.", D(t.sgd_updates));
    MetricFamily& positives = x.Family(
        "robocse_training_positives_total",
        "Positive triples trained on: fresh (passes over new observations) or replayed (older ones).",
        MetricType::Counter);
    positives.metric.push_back(Exposition::CounterMetric(D(t.fresh_positives), {{"kind", "fresh"}}));
    positives.metric.push_back(Exposition::CounterMetric(D(t.replay_positives), {{"kind", "replay"}}));
    x.Counter("robocse_training_step_seconds_total", "Wall time spent inside training steps.",
              t.train_seconds);
    x.Counter("robocse_training_throttled_seconds_total", "Time the trainer slept to keep to --cpu-share.",
              t.throttled_seconds);
    x.Gauge("robocse_training_loss", "Recent mean loss per SGD update.", t.loss);
    x.Gauge("robocse_training_trained_through_seq",
            "Every observation up to this seq had its first training pass.", D(t.trained_through_seq));
    x.Gauge("robocse_training_served_through_seq",
            "Trained-through seq of the newest snapshot the trainer served.", D(t.served_through_seq));
    x.Gauge("robocse_training_lag_observations",
            "Acknowledged observations no served snapshot was trained on yet.", D(t.lag_observations));
    x.Gauge("robocse_training_lag_seconds",
            "Age of the oldest acknowledged observation no served snapshot was trained on yet; 0 when none.",
            t.lag_seconds);
    x.Gauge("robocse_training_ack_to_served_p50_seconds",
            "Median time from an observe acknowledgement to the first served snapshot trained on it "
            "(last 4096 acknowledgements).",
            t.ack_to_served.p50_seconds);
    x.Gauge("robocse_training_ack_to_served_p99_seconds", "99th percentile of the same.",
            t.ack_to_served.p99_seconds);
    x.Gauge("robocse_training_ack_to_served_max_seconds", "Largest of the same.",
            t.ack_to_served.max_seconds);
    x.Counter("robocse_training_publishes_total", "Snapshots the online trainer published.", D(t.publishes));
    x.Counter("robocse_training_backoffs_total", "Times the trainer waited because requests were queued.",
              D(t.backoffs));
    x.Counter("robocse_training_catch_up_steps_total",
              "Online steps of first passes only, taken while the trainer was behind the stream.",
              D(t.catch_up_steps));
    x.Counter("robocse_training_errors_total", "Errors inside the trainer (each retried).", D(t.errors));
  }

  // ---- process
  if (stats.ok()) {
    x.Gauge("robocse_resident_memory_bytes", "Resident memory of the daemon.", D(stats->rss_bytes));
    x.Gauge("robocse_uptime_seconds", "Seconds since the daemon started serving.", stats->uptime_s);
  }
  MetricFamily& info = x.Family(
      "robocse_build_info", "Always 1; the labels name the software and its protocol.", MetricType::Gauge);
  info.metric.push_back(Exposition::GaugeMetric(1, {{"protocol", "1"}, {"server", kServerName}}));
  return x.Take();
}

class DaemonCollectable : public prometheus::Collectable {
 public:
  explicit DaemonCollectable(MetricsSources sources) : sources_(std::move(sources)) {}
  std::vector<MetricFamily> Collect() const override { return robocse::Collect(sources_); }

 private:
  const MetricsSources sources_;
};

}  // namespace

Status CheckMetricsBind(const std::string& bind) {
  auto bad = [&bind](const std::string& why) {
    return Status::InvalidArgument("metrics bind '" + bind + "' must be HOST:PORT with HOST an IP address " +
                                   "(127.0.0.1, [::1]) and PORT 0..65535: " + why);
  };
  const size_t colon = bind.rfind(':');
  if (colon == std::string::npos) return bad("no ':PORT'");
  const std::string host = bind.substr(0, colon), port = bind.substr(colon + 1);
  unsigned value = 0;
  const auto [end, ec] = std::from_chars(port.data(), port.data() + port.size(), value);
  if (port.empty() || ec != std::errc() || end != port.data() + port.size() || value > 65535) {
    return bad("'" + port + "' is not a port");
  }
  unsigned char addr[16];
  if (host.size() > 2 && host.front() == '[' && host.back() == ']') {
    if (inet_pton(AF_INET6, host.substr(1, host.size() - 2).c_str(), addr) != 1) {
      return bad("'" + host + "' is not an IPv6 address");
    }
  } else if (inet_pton(AF_INET, host.c_str(), addr) != 1) {
    return bad("'" + host + "' is not an IPv4 address");
  }
  return Status::OK();
}

struct MetricsEndpoint::Impl {
  // The exposer holds the collectable by weak_ptr; it is destroyed first.
  std::shared_ptr<DaemonCollectable> collectable;
  std::unique_ptr<prometheus::Exposer> exposer;
};

Result<std::unique_ptr<MetricsEndpoint>> MetricsEndpoint::Start(const std::string& bind,
                                                                MetricsSources sources) {
  ROBOCSE_RETURN_IF_ERROR(CheckMetricsBind(bind));
  if (sources.server == nullptr || sources.server->service() == nullptr || sources.store == nullptr) {
    return Status::InvalidArgument("the metrics endpoint needs a server with its service, and a store");
  }
  auto impl = std::make_unique<Impl>();
  impl->collectable = std::make_shared<DaemonCollectable>(std::move(sources));
  try {
    impl->exposer = std::make_unique<prometheus::Exposer>(bind, /*num_threads=*/2);
  } catch (const std::exception& e) {
    return Status::IOError("cannot serve metrics on " + bind +
                           " (address in use or not this machine's?): " + e.what());
  }
  impl->exposer->RegisterCollectable(impl->collectable);
  const std::vector<int> ports = impl->exposer->GetListeningPorts();
  if (ports.empty()) return Status::IOError("the metrics endpoint on " + bind + " reports no listening port");
  const std::string url =
      "http://" + bind.substr(0, bind.rfind(':')) + ":" + std::to_string(ports[0]) + "/metrics";
  return std::unique_ptr<MetricsEndpoint>(new MetricsEndpoint(std::move(impl), url));
}

MetricsEndpoint::MetricsEndpoint(std::unique_ptr<Impl> impl, std::string url)
    : impl_(std::move(impl)), url_(std::move(url)) {}

MetricsEndpoint::~MetricsEndpoint() { impl_->exposer.reset(); }

}  // namespace robocse
