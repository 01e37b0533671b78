//! `/metrics`: the Prometheus text format (OpenMetrics when the scraper asks for it), encoded
//! by `prometheus-client` from the newest state the tokio side drained. The counters live in
//! the loop's stats and are mirrored here, never counted twice: a custom collector reads them
//! at each scrape.

use std::borrow::Cow;

use hyper::StatusCode;
use hyper::header::ACCEPT;
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;

use super::{Reply, Req, Router};

/// The OpenMetrics text format's content type.
pub const OPENMETRICS: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Whether the scraper's `Accept` asks for OpenMetrics (Prometheus sends it first).
fn wants_openmetrics(req: &Req) -> bool {
    req.headers
        .get_all(ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.contains("application/openmetrics-text"))
}

/// The reply to `GET /metrics`.
pub fn reply(router: &Router, req: &Req) -> Reply {
    let mut registry = Registry::with_prefix_and_labels(
        "cstrctl",
        [(Cow::Borrowed("reactor"), Cow::Owned(router.reactor.clone()))].into_iter(),
    );
    registry.register_collector(Box::new(BuildInfo));
    let mut text = String::with_capacity(16 * 1024);
    let (encoded, content_type) = if wants_openmetrics(req) {
        (prometheus_client::encoding::text::encode(&mut text, &registry), OPENMETRICS)
    } else {
        (
            prometheus_client::encoding::prometheus_text::encode(&mut text, &registry),
            prometheus_client::encoding::prometheus_text::CONTENT_TYPE,
        )
    };
    match encoded {
        Ok(()) => Reply::full(content_type, text),
        Err(_) => Reply::text(StatusCode::INTERNAL_SERVER_ERROR, "metrics: encoding failed"),
    }
}

/// `cstrctl_build_info{version}` 1.
#[derive(Debug)]
struct BuildInfo;

impl Collector for BuildInfo {
    fn encode(&self, mut e: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let g = ConstGauge::new(1i64);
        let mut m = e.encode_descriptor(
            "build_info",
            "The running cstrctl's version (always 1)",
            None,
            MetricType::Gauge,
        )?;
        g.encode(m.encode_family(&[("version", env!("CARGO_PKG_VERSION"))])?)?;
        Ok(())
    }
}
